//! citydiff: city-scale scene change detection from two point clouds (Yew & Lee, ICRA 2021).
//!
//! See `ARCHITECTURE.md` for the data flow. Modules, in data-flow order:
//! - [`reconstruct`]: images and GNSS poses to a geo-registered COLMAP model (optional);
//! - [`io`]: the readers (streams of chunks) and writers of every format;
//! - [`cloud`]: the columnar point chunk every stage works on;
//! - [`sfm`]: the SfM model (poses, images, tracks);
//! - [`camera`]: COLMAP's camera models, projection and unprojection;
//! - [`crs`]: coordinate systems and reprojection;
//! - [`tiling`]: the shared tile grid and the Morton order;
//! - [`store`]: ingest into the memory-mapped tile store, and its reading;
//! - [`knn`]: the kd-tree of registration and comparison;
//! - [`register`]: per-tile non-rigid registration and the blended warp field;
//! - [`compare`]: per-tile change detection on the registered epochs;
//! - [`pipeline`]: the tile stages over the store, then stitching and the outputs;
//! - [`eval`]: scores of a change result against the synthetic truth.
//!
//! Beside the flow: [`synth`] (the synthetic city that [`eval`] scores against), [`inspect`]
//! (`citydiff inspect`), [`config`] (the parameters), [`cli`] (the command line).

// `!(x > 0.0)` is how the crate refuses NaN together with the out-of-range values; the
// `partial_cmp` spelling clippy suggests hides that.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod camera;
pub mod cli;
pub mod cloud;
pub mod compare;
pub mod config;
pub mod crs;
pub mod eval;
pub mod inspect;
pub mod io;
pub mod knn;
pub mod pipeline;
pub mod reconstruct;
pub mod register;
pub mod sfm;
pub mod store;
pub mod synth;
pub mod tiling;

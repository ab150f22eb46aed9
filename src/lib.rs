//! citydiff: city-scale scene change detection from two point clouds (Yew & Lee, ICRA 2021).
//!
//! See `ARCHITECTURE.md` for the data flow. Modules, in data-flow order:
//! [`io`] (readers and writers), [`cloud`] and [`sfm`]/[`camera`] (the data model),
//! [`crs`] (coordinate systems), [`config`] (parameters), [`cli`] (the command line).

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

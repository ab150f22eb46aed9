//! The synthetic city generator. Placeholder being implemented.

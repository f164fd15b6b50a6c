//! Maps: COLMAP import, georeference, the on-disk bundle and the loaded in-memory map.
//!
//! A SensLoc map holds the reference images (pose, centre, principal axis, intrinsics, observed
//! points), one global descriptor per image, and the 3D points with one averaged XFeat descriptor
//! each. [`build`] makes a bundle from a COLMAP model ([`colmap`], [`georef`]); [`bundle`] writes,
//! loads and validates it; [`vlad`] is the global descriptor shared with the query side.

pub mod build;
pub mod bundle;
pub mod colmap;
pub mod georef;
pub mod inspect;
pub mod plot;
pub mod queries;
pub mod scene;
pub mod synth;
pub mod triangulate;
pub mod vlad;

pub use bundle::{LoadOptions, Map, MapImage};

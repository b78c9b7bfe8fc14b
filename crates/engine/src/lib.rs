//! The engine: meshes, operators, the factored deformation session, head
//! pose, transfer and the one frame pipeline. No HTTP and no images: input
//! is points and displacements, output is vertex positions.
//!
//! Conventions: image points are pixels with y down; mesh positions are
//! mesh units with y up (the mesh's own axes).

pub mod cancel;
pub mod deform;
pub mod expression;
pub mod geom;
pub mod index;
pub mod landmarks;
pub mod laplacian;
pub mod mesh;
pub mod pipeline;
pub mod pose;
pub mod smoothing;
pub mod transfer;

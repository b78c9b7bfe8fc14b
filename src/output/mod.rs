//! What goes out: clips encoded as morph targets, glTF/GLB writing, and
//! the software renderer of the sample video.

pub mod animation;
pub mod gltf;
pub mod render;

//! What goes out: clips encoded as morph targets, blendshape weights for
//! the avatar's own rig, glTF/GLB writing, and the software renderer of the
//! sample video.

pub mod animation;
pub mod blendshapes;
pub mod gltf;
pub mod render;

//! GLB output.

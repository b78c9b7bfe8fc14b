//! The binary's tools, outside the library's API: `visage bench` and
//! `visage demo`.

pub mod bench;
pub mod demo;
pub mod expression_model;

//! One module per `sylva` subcommand.

pub mod bench;
pub mod render;
pub mod scene;

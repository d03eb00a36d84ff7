//! One module per `sylva` subcommand.

pub mod bench;
pub mod bench_lb;
pub mod lb;
pub mod render;
pub mod scene;

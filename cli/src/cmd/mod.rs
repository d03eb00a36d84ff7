//! One module per `sylva` subcommand.

pub mod bench;
pub mod bench_dispatch;
pub mod bench_fidelity;
pub mod bench_lb;
pub mod bench_scaling;
pub mod coordinator;
pub mod credentials;
pub mod farm_config;
pub mod fetch;
pub mod lb;
pub mod render;
pub mod scene;
pub mod status;
pub mod submit;
pub mod worker;

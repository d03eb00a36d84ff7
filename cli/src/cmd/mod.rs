//! One module per `sylva` subcommand.

pub mod scene;

//! The `sylva` command-line tool.

fn main() {}

//! The `mesopic` command-line program.
fn main() {}

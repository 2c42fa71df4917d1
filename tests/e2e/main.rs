//! End-to-end tests of the built `dv` binary (compiled as a test of `dv-cli`, so cargo builds
//! the binary first).

mod bad_input;
mod cli;
mod common;
mod faults;
mod robot;

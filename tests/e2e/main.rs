//! End-to-end tests of the built `dv` binary (compiled as a test of `dv-cli`, so cargo builds
//! the binary first).

mod cli;
mod common;
mod faults;
mod robot;

//! The `dv` command. **Not implemented yet** (issue 5): it only reports that.

fn main() -> std::process::ExitCode {
    eprintln!("dv: the command-line tool is not implemented yet (see issue 5); run `cargo run -p dv-core --example toy` for the sampler demo");
    std::process::ExitCode::FAILURE
}

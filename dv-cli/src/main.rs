//! `dv`: stereo depth with DiffuVolume on edge devices — a thin shell over `dv-tract`.

mod bench;
mod colormap;
mod datasets;
mod embedded;
mod eval;
mod infer;
mod model;
mod progress;
mod report;
mod run;
mod sequence;
#[cfg(unix)]
mod signals;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};
use dv_cli::{io, metric};
use std::process::ExitCode;

/// Freed blocks kept for the next frame's identical tensors (dv_tract::alloc): none until a
/// pipeline applies its memory policy (`--retain`, `run::ModelArgs::pipeline`).
const RETAIN_BYTES: usize = 0;

/// Whether the global allocator keeps freed large ranges mapped for reuse (mimalloc, the
/// static x86_64 build): huge pages stay off over it
/// (`dv_tract::alloc::RetainLarge::set_huge_pages`).
pub(crate) const ALLOCATOR_REUSES_RANGES: bool = cfg!(all(target_env = "musl", target_arch = "x86_64"));

// The static x86_64 build: musl's malloc is slow for tract's per-op buffers (see Cargo.toml).
#[cfg(all(target_env = "musl", target_arch = "x86_64"))]
#[global_allocator]
pub(crate) static GLOBAL: dv_tract::alloc::RetainLarge<mimalloc::MiMalloc> =
    dv_tract::alloc::RetainLarge::new(mimalloc::MiMalloc, RETAIN_BYTES);

#[cfg(not(all(target_env = "musl", target_arch = "x86_64")))]
#[global_allocator]
pub(crate) static GLOBAL: dv_tract::alloc::RetainLarge<std::alloc::System> =
    dv_tract::alloc::RetainLarge::new(std::alloc::System, RETAIN_BYTES);

/// Stereo depth with DiffuVolume: a diffusion-model filter over the cost volume of a small
/// stereo network, running on the CPU through tract. The reference model is built in.
#[derive(Parser, Debug)]
#[command(name = "dv", version, propagate_version = true, arg_required_else_help = true)]
#[command(after_help = "Examples:
  dv demo                                   run the built-in model on the built-in sample
  dv infer left.png right.png -o disp.pfm --color disp_color.png
  dv eval --format kitti2015 ~/data/kitti/training --json
  dv bench --size 640x480
  dv model info

Exit status: 0 success, 1 error, 2 bad command line, 3 some frames of an evaluation failed.")]
struct Cli {
    /// Print the whole error chain.
    #[arg(long, short, global = true)]
    verbose: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Disparity for a rectified pair, or for a sequence of them (two folders or patterns).
    Infer(Box<infer::InferArgs>),
    /// Run the built-in model on the built-in synthetic sample and score it.
    Demo(infer::DemoArgs),
    /// Score a dataset folder against its ground truth.
    Eval(eval::EvalArgs),
    /// Per-stage timings and peak memory on a synthetic pair.
    Bench(bench::BenchArgs),
    /// Inspect, validate or convert a model bundle.
    #[command(subcommand)]
    Model(model::ModelCommand),
}

/// `dv eval … | head` closes stdout early: end quietly with the shell's SIGPIPE status instead
/// of the panic `println!` raises on a broken pipe.
fn quiet_on_broken_pipe() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let msg = info
            .payload()
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| info.payload().downcast_ref::<&str>().copied())
            .unwrap_or("");
        if msg.contains("Broken pipe") {
            std::process::exit(141);
        }
        default(info);
    }));
}

fn main() -> ExitCode {
    quiet_on_broken_pipe();
    #[cfg(unix)]
    signals::on_termination(io::remove_staged);
    let matches = Cli::command().get_matches();
    let cli = Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    let result = match cli.command {
        Command::Infer(a) if sequence::is_sequence(&a.left) || sequence::is_sequence(&a.right) => sequence::infer(&a),
        Command::Infer(a) => infer::infer(*a),
        Command::Demo(a) => infer::demo(a),
        Command::Eval(a) => eval::eval(a),
        Command::Bench(mut a) => {
            // `dv bench --threads 2` means two threads, not the list's default.
            let given = |id: &str| {
                matches.subcommand_matches("bench").and_then(|m| m.value_source(id))
                    == Some(clap::parser::ValueSource::CommandLine)
            };
            a.precision_given = given("precision");
            a.threads_given = given("threads");
            bench::bench(a)
        }
        Command::Model(c) => model::model(c),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            if cli.verbose {
                eprintln!("dv: error: {e:?}");
            } else {
                eprintln!("dv: error: {e:#}");
            }
            ExitCode::FAILURE
        }
    }
}

//! `dv-fuzz`: a mutation fuzzer for the targets of `dv_fuzz` that runs on stable Rust without
//! instrumentation — CI's brief runs and the replay of the committed corpora. It has no
//! coverage feedback; the long runs use libFuzzer (`tests/fuzz/README.md`).
//!
//! ```text
//! dv-fuzz TARGET|all [--execs N] [--seconds S] [--seed S] [--timeout-ms MS] [--max-len BYTES] [--crashes DIR]
//! ```
//!
//! Every input of `tests/fuzz/corpus/TARGET/` and `tests/fuzz/regressions/TARGET/` runs once,
//! then N mutants of them (or as many as fit in `--seconds` a target). A panic, an input slower than the timeout or one whose run
//! allocates more than 512 MB live is a finding: saved under `--crashes` and counted; the
//! exit status is 1 if there was any.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// Counts live and peak heap bytes, so that a run's peak can be checked.
struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);
/// Whether a target is running (its panics are findings, not printed).
static IN_TARGET: AtomicBool = AtomicBool::new(false);

// SAFETY: forwards to `System`, only counting.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: the caller's contract, forwarded.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let live = LIVE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(live, Ordering::Relaxed);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
        // SAFETY: the caller's contract, forwarded.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Live bytes one run may reach above what was live before it.
const MEMORY_LIMIT: usize = 512 << 20;

/// A small, seedable generator (SplitMix64): the mutants of a seed are reproducible.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (`n > 0`).
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// Integers that parsers get wrong: boundaries of sizes and signs, in the widths they read.
const INTERESTING: [u64; 12] = [
    0,
    1,
    2,
    0x7f,
    0x80,
    0xff,
    0x7fff,
    0xffff,
    0x7fff_ffff,
    0xffff_ffff,
    200_000,
    u64::MAX,
];

/// Tokens of the text formats (PFM headers, calibrations, TOML manifests) to splice in.
const TOKENS: [&[u8]; 14] = [
    b"Pf\n",
    b"PF\n",
    b"-1.0\n",
    b" 1e308 ",
    b"nan",
    b"inf",
    b"%YAML:1.0\n",
    b"!!opencv-matrix",
    b"data: [",
    b"<opencv_storage>",
    b"\"baseline_meters\": ",
    b"format = 1\n",
    b"sizes = [[",
    b"[graphs.aggregator]\n",
];

/// One to eight random edits of `input`, sometimes spliced with `other`, at most `max_len` bytes.
fn mutate(rng: &mut Rng, input: &[u8], other: &[u8], max_len: usize) -> Vec<u8> {
    let mut d = input.to_vec();
    for _ in 0..1 + rng.below(8) {
        let len = d.len();
        match rng.below(9) {
            0 if len > 0 => {
                let i = rng.below(len);
                d[i] ^= 1 << rng.below(8);
            }
            1 if len > 0 => {
                let i = rng.below(len);
                d[i] = rng.next() as u8;
            }
            2 => {
                let i = rng.below(len + 1);
                let n = 1 + rng.below(16);
                let bytes: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                d.splice(i..i, bytes);
            }
            3 if len > 0 => {
                let i = rng.below(len);
                let n = 1 + rng.below((len - i).min(64));
                d.drain(i..i + n);
            }
            4 if len > 0 => {
                let i = rng.below(len);
                let n = 1 + rng.below((len - i).min(64));
                let chunk = d[i..i + n].to_vec();
                let at = rng.below(len + 1);
                d.splice(at..at, chunk);
            }
            5 if len >= 8 => {
                let v = INTERESTING[rng.below(INTERESTING.len())];
                let width = [1, 2, 4, 8][rng.below(4)];
                let i = rng.below(len - width + 1);
                let bytes = if rng.below(2) == 0 {
                    v.to_le_bytes()
                } else {
                    v.to_be_bytes()
                };
                d[i..i + width].copy_from_slice(&bytes[..width]);
            }
            6 => {
                let t = TOKENS[rng.below(TOKENS.len())];
                let i = rng.below(len + 1);
                d.splice(i..i, t.iter().copied());
            }
            7 if !other.is_empty() => {
                let cut = rng.below(len + 1);
                let from = rng.below(other.len());
                d.truncate(cut);
                d.extend_from_slice(&other[from..]);
            }
            8 if len > 0 => {
                let keep = rng.below(len);
                d.truncate(keep);
            }
            _ => {}
        }
    }
    d.truncate(max_len);
    d
}

/// The contents of the files of `dir`.
fn inputs(dir: &Path) -> Vec<Vec<u8>> {
    dv_fuzz::files(dir)
        .iter()
        .filter_map(|p| std::fs::read(p).ok())
        .collect()
}

struct Args {
    targets: Vec<String>,
    execs: u64,
    seconds: Option<f64>,
    seed: u64,
    timeout: Duration,
    max_len: usize,
    crashes: PathBuf,
}

fn parse_args() -> Result<Args, String> {
    let mut it = std::env::args().skip(1);
    let mut args = Args {
        targets: vec![],
        execs: 10_000,
        seconds: None,
        seed: 0,
        timeout: Duration::from_secs(2),
        max_len: 1 << 20,
        crashes: PathBuf::from("target/fuzz-crashes"),
    };
    let num = |v: Option<String>, what: &str| -> Result<u64, String> {
        v.and_then(|s| s.parse().ok())
            .ok_or_else(|| format!("{what} needs a whole number"))
    };
    while let Some(a) = it.next() {
        match a.as_str() {
            "--execs" => args.execs = num(it.next(), "--execs")?,
            "--seed" => args.seed = num(it.next(), "--seed")?,
            "--seconds" => args.seconds = Some(num(it.next(), "--seconds")? as f64),
            "--timeout-ms" => args.timeout = Duration::from_millis(num(it.next(), "--timeout-ms")?),
            "--max-len" => args.max_len = num(it.next(), "--max-len")? as usize,
            "--crashes" => args.crashes = it.next().map(PathBuf::from).ok_or("--crashes needs a folder")?,
            "all" => args.targets.extend(dv_fuzz::TARGETS.iter().map(|t| t.to_string())),
            t if dv_fuzz::TARGETS.contains(&t) => args.targets.push(t.into()),
            other => {
                return Err(format!(
                    "unknown argument `{other}`; usage: dv-fuzz TARGET|all [--execs N] [--seconds S] [--seed S] \
                     [--timeout-ms MS] [--max-len BYTES] [--crashes DIR]; targets: {}",
                    dv_fuzz::TARGETS.join(", ")
                ))
            }
        }
    }
    if args.targets.is_empty() {
        return Err(format!("name a target or `all` ({})", dv_fuzz::TARGETS.join(", ")));
    }
    Ok(args)
}

/// What one input did, if anything was wrong.
fn finding(target: &str, data: &[u8], timeout: Duration) -> Option<String> {
    let before = LIVE.load(Ordering::Relaxed);
    PEAK.store(before, Ordering::Relaxed);
    let t0 = Instant::now();
    IN_TARGET.store(true, Ordering::Relaxed);
    let r = std::panic::catch_unwind(|| dv_fuzz::run(target, data));
    IN_TARGET.store(false, Ordering::Relaxed);
    let (took, peak) = (t0.elapsed(), PEAK.load(Ordering::Relaxed).saturating_sub(before));
    match r {
        Err(_) => Some("panic".into()),
        Ok(Err(e)) => Some(e),
        Ok(Ok(_)) if took > timeout => Some(format!("slow: {} ms", took.as_millis())),
        Ok(Ok(_)) if peak > MEMORY_LIMIT => Some(format!("memory: {} MB live", peak >> 20)),
        Ok(Ok(_)) => None,
    }
}

fn main() -> ExitCode {
    let args = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("dv-fuzz: {e}");
            return ExitCode::from(2);
        }
    };
    // A target's panics are findings, reported once each below; any other panic is printed.
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if !IN_TARGET.load(Ordering::Relaxed) {
            default_hook(info);
        }
    }));
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut total = 0;
    for target in &args.targets {
        let mut seeds = inputs(&root.join("corpus").join(target));
        seeds.extend(inputs(&root.join("regressions").join(target)));
        if seeds.is_empty() {
            seeds.push(vec![]);
        }
        let mut rng = Rng(args.seed
            ^ target
                .bytes()
                .fold(0u64, |h, b| h.wrapping_mul(31).wrapping_add(u64::from(b))));
        let (mut found, mut slowest, t0) = (0, Duration::ZERO, Instant::now());
        let mut execs = seeds.len() as u64 + args.execs;
        for i in 0..execs {
            // The seeds always run; mutants while the time budget lasts.
            if i >= seeds.len() as u64 && args.seconds.is_some_and(|s| t0.elapsed().as_secs_f64() > s) {
                execs = i;
                break;
            }
            let data = match seeds.get(i as usize) {
                Some(s) => s.clone(),
                None => {
                    let a = &seeds[rng.below(seeds.len())];
                    let b = &seeds[rng.below(seeds.len())];
                    mutate(&mut rng, a, b, args.max_len)
                }
            };
            let t1 = Instant::now();
            let f = finding(target, &data, args.timeout);
            slowest = slowest.max(t1.elapsed());
            if let Some(what) = f {
                found += 1;
                let dir = args.crashes.join(target);
                let file = dir.join(format!("{target}-{i}"));
                let saved = std::fs::create_dir_all(&dir).and_then(|()| std::fs::write(&file, &data));
                match saved {
                    Ok(()) => eprintln!("{target}: {what} on input {i}, saved as {}", file.display()),
                    Err(e) => eprintln!("{target}: {what} on input {i} (not saved: {e})"),
                }
            }
        }
        let secs = t0.elapsed().as_secs_f64();
        println!(
            "{target}: {execs} executions ({} seeds) in {secs:.1} s ({:.0}/s), slowest {} ms, {found} findings",
            seeds.len(),
            execs as f64 / secs.max(1e-9),
            slowest.as_millis()
        );
        total += found;
    }
    if total > 0 {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    }
}

//! What a robot runs: anytime inference (`--deadline-ms`, `--max-steps`, DESIGN.md §1.7) and
//! sequences of pairs (folders or quoted patterns, one load, a broken pair skipped).

use crate::common::*;
use std::path::{Path, PathBuf};

/// `dv infer` of synthetic frame `i` into `out` with `extra` options; returns stderr.
fn infer(i: usize, out: &Path, extra: &[&str]) -> String {
    let (l, r, _) = frame(i);
    let mut args = vec!["infer", s(&l), s(&r), "-o", s(out)];
    args.extend_from_slice(extra);
    String::from_utf8_lossy(&ok(&args).stderr).into_owned()
}

fn bytes(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn a_cut_short_frame_is_the_full_runs_step_and_the_base_when_nothing_fits() {
    let t = tempfile::tempdir().unwrap();
    let p = |n: &str| t.path().join(n);
    let (_, config) = default_method();
    assert!(config.steps >= 2, "the shipped default has steps to cut");
    infer(1, &p("full.pfm"), &["--save-steps", s(&p("steps"))]);
    infer(1, &p("base.pfm"), &["--preset", "base"]);
    let said = infer(1, &p("k0.pfm"), &["--max-steps", "0"]);
    assert!(said.contains("ran the base pass alone"), "{said}");
    assert_eq!(
        bytes(&p("k0.pfm")),
        bytes(&p("base.pfm")),
        "cut at 0: the base network's answer"
    );
    for k in 1..config.steps {
        let out = p(&format!("k{k}.pfm"));
        let said = infer(1, &out, &["--max-steps", &k.to_string()]);
        assert!(
            said.contains(&format!("ran {k} of {} DDIM steps", config.steps)),
            "{said}"
        );
        let step = p(&format!("steps/step_{}_disparity.pfm", k - 1));
        assert_eq!(read_pfm(&out), read_pfm(&step), "cut at {k}: the full run's step {k}");
        assert_ne!(bytes(&out), bytes(&p("full.pfm")), "the cut changed the answer");
    }
    // A count past the schedule, and a deadline nothing misses, change no bit.
    infer(1, &p("many.pfm"), &["--max-steps", "32"]);
    assert_eq!(bytes(&p("many.pfm")), bytes(&p("full.pfm")));
    let said = infer(1, &p("late.pfm"), &["--deadline-ms", "100000000", "--json"]);
    assert!(
        said.contains(&format!("ran {} of {}", config.steps, config.steps)),
        "{said}"
    );
    assert_eq!(bytes(&p("late.pfm")), bytes(&p("full.pfm")));
    // A deadline shorter than the base pass: the base result, and the report says so.
    let said = infer(1, &p("soon.pfm"), &["--deadline-ms", "0.001"]);
    assert!(said.contains("missed"), "{said}");
    assert_eq!(bytes(&p("soon.pfm")), bytes(&p("base.pfm")));
}

#[test]
fn steps_run_are_reported_in_json() {
    let t = tempfile::tempdir().unwrap();
    let (l, r, _) = frame(0);
    let out = t.path().join("d.pfm");
    let o = ok(&["infer", s(&l), s(&r), "-o", s(&out), "--max-steps", "1", "--json"]);
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).expect("JSON on stdout");
    assert_eq!(doc["frames"], 1);
    assert_eq!(doc["per_frame"][0]["steps_done"], 1);
    assert_eq!(doc["per_frame"][0]["name"], "left");
    assert!(doc["latency_ms"]["median"].as_f64().unwrap() > 0.0);
}

/// A folder pair of synthetic frames 0..n (n ≤ 3), named `f0000…`, with the left image
/// `f0002` broken when `broken`.
fn sequence(root: &Path, n: usize, broken: bool) -> (PathBuf, PathBuf) {
    let (ld, rd) = (root.join("left"), root.join("right"));
    std::fs::create_dir_all(&ld).unwrap();
    std::fs::create_dir_all(&rd).unwrap();
    for i in 0..n {
        let (l, r, _) = frame(i);
        std::fs::copy(l, ld.join(format!("f{i:04}.png"))).unwrap();
        std::fs::copy(r, rd.join(format!("f{i:04}.png"))).unwrap();
    }
    if broken {
        std::fs::write(ld.join("f0002.png"), b"\x89PNG not really").unwrap();
    }
    // Not an image: a listing keeps images only.
    std::fs::write(ld.join("notes.txt"), b"rig 3").unwrap();
    (ld, rd)
}

#[test]
fn a_sequence_writes_every_pair_as_single_runs_do_and_skips_a_broken_one() {
    let t = tempfile::tempdir().unwrap();
    let (ld, rd) = sequence(t.path(), 3, true);
    let (out, col, unc) = (t.path().join("out"), t.path().join("col"), t.path().join("unc"));
    let o = dv(&[
        "infer",
        s(&ld),
        s(&rd),
        "-o",
        s(&out),
        "--color",
        s(&col),
        "--uncertainty",
        s(&unc),
        "--json",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(3), "some pairs failed:\n{err}");
    assert!(err.contains("f0002: skipped"), "{err}");
    assert!(err.contains("1 of 3 pairs failed"), "{err}");
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).expect("JSON summary");
    assert_eq!(doc["frames"], 3);
    assert_eq!(doc["failed"][0]["name"], "f0002");
    assert_eq!(doc["per_frame"].as_array().unwrap().len(), 2);
    for key in ["median", "p95", "max"] {
        assert!(doc["latency_ms"][key].as_f64().unwrap() > 0.0, "{key}");
    }
    for i in [0, 1] {
        let single = t.path().join(format!("single{i}.pfm"));
        infer(i, &single, &[]);
        let name = format!("f{i:04}");
        assert_eq!(bytes(&out.join(format!("{name}.pfm"))), bytes(&single), "{name}");
        assert!(col.join(format!("{name}.png")).is_file() && unc.join(format!("{name}.pfm")).is_file());
    }
    for d in [&out, &col, &unc] {
        assert!(
            !d.join("f0002.pfm").exists() && !d.join("f0002.png").exists(),
            "nothing for the broken pair"
        );
        let stray: Vec<_> = std::fs::read_dir(d)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().starts_with(".dv-"))
            .collect();
        assert!(stray.is_empty(), "temporaries left in {}", d.display());
    }
}

#[test]
fn quoted_patterns_pair_by_sorted_name_and_png_files_are_kitti() {
    let t = tempfile::tempdir().unwrap();
    let (ld, rd) = sequence(t.path(), 2, false);
    let out = t.path().join("out");
    let (lp, rp) = (ld.join("f*.png"), rd.join("f000?.png"));
    let o = ok(&[
        "infer",
        s(&lp),
        s(&rp),
        "-o",
        s(&out),
        "--ext",
        "png",
        "--max-steps",
        "0",
    ]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("f0000") && text.contains("f0001") && text.contains("0/"),
        "{text}"
    );
    let base = t.path().join("base.png");
    infer(1, &base, &["--preset", "base"]);
    assert_eq!(
        bytes(&out.join("f0001.png")),
        bytes(&base),
        "pattern pair 1, cut at 0 = base"
    );
}

#[test]
fn bad_sequences_fail_cleanly() {
    let t = tempfile::tempdir().unwrap();
    let (ld, rd) = sequence(t.path(), 2, false);
    let out = t.path().join("never");
    let (l1, _, _) = frame(0);
    let empty = t.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let file = t.path().join("a-file");
    std::fs::write(&file, b"x").unwrap();
    std::fs::remove_file(rd.join("f0001.png")).unwrap();
    let cases: Vec<(Vec<&str>, &Path, &str)> = vec![
        (vec![s(&ld), s(&rd)], &out, "has 2 images but"),
        (vec![s(&ld), s(&l1)], &out, "both folders or patterns"),
        (vec![s(&empty), s(&empty)], &out, "no images"),
        (vec![s(&ld), s(&ld), "--save-steps", "steps"], &out, "takes one pair"),
    ];
    for (mut args, o, expect) in cases {
        args.splice(0..0, ["infer"]);
        args.extend(["-o", s(o)]);
        bad(&args, o, expect);
    }
    let pattern = t.path().join("nothing-*.png");
    bad(&["infer", s(&pattern), s(&pattern), "-o", s(&out)], &out, "no images");
    let unclosed = t.path().join("[a.png");
    bad(
        &["infer", s(&unclosed), s(&unclosed), "-o", s(&out)],
        &out,
        "bad pattern",
    );
    // -o names a file: a sequence writes a folder (the file is left as it was).
    let o = dv(&["infer", s(&ld), s(&ld), "-o", s(&file)]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("is a file"));
    assert_eq!(bytes(&file), b"x");
    for (flag, value, expect) in [
        ("--deadline-ms", "0", "positive number of milliseconds"),
        ("--deadline-ms=-3", "", "positive number of milliseconds"),
        ("--deadline-ms", "soon", "positive number of milliseconds"),
        ("--max-steps=-1", "", "invalid value"),
    ] {
        let o1 = t.path().join("one.pfm");
        let (l, r, _) = frame(0);
        let mut args = vec!["infer", s(&l), s(&r), "-o", s(&o1), flag];
        args.extend((!value.is_empty()).then_some(value));
        bad(&args, &o1, expect);
    }
    let (l, r, _) = frame(0);
    let o1 = t.path().join("one.pfm");
    bad(
        &[
            "infer",
            s(&l),
            s(&r),
            "-o",
            s(&o1),
            "--deadline-ms",
            "5",
            "--max-steps",
            "1",
        ],
        &o1,
        "cannot be used with",
    );
}

#[test]
fn warm_start_reports_each_frames_start_and_cold_starts_at_a_scene_cut() {
    let t = tempfile::tempdir().unwrap();
    // Three unrelated scenes: the first is cold, the others are cuts (or follow an unsure answer).
    let (ld, rd) = sequence(t.path(), 3, false);
    let out = t.path().join("out");
    let o = ok(&["infer", s(&ld), s(&rd), "-o", s(&out), "--warm-start", "--json"]);
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(doc["starts"]["warm"], 0, "{doc}");
    assert_eq!(doc["starts"]["cold"], 1, "{doc}");
    let later: Vec<_> = doc["per_frame"].as_array().unwrap()[1..]
        .iter()
        .map(|f| f["start"].clone())
        .collect();
    assert!(later.iter().all(|s| s == "scene-cut" || s == "unsure"), "{later:?}");
    // One scene three times: never a cut.
    let same = t.path().join("same");
    let (l, r, _) = frame(0);
    for side in ["l", "r"] {
        std::fs::create_dir_all(same.join(side)).unwrap();
        for k in 0..3 {
            std::fs::copy(
                if side == "l" { &l } else { &r },
                same.join(side).join(format!("{k}.png")),
            )
            .unwrap();
        }
    }
    let o = ok(&[
        "infer",
        s(&same.join("l")),
        s(&same.join("r")),
        "-o",
        s(&t.path().join("o2")),
        "--warm-start",
        "--json",
    ]);
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(doc["starts"]["scene_cut"], 0, "{doc}");
    assert_eq!(doc["per_frame"].as_array().unwrap().len(), 3);
    // Where it makes no sense, it is refused.
    let one = t.path().join("one.pfm");
    bad(
        &["infer", s(&l), s(&r), "-o", s(&one), "--warm-start"],
        &one,
        "takes a sequence",
    );
    let never = t.path().join("never");
    bad(
        &[
            "infer",
            s(&ld),
            s(&rd),
            "-o",
            s(&never),
            "--warm-start",
            "--preset",
            "base",
        ],
        &never,
        "needs a sampler",
    );
}

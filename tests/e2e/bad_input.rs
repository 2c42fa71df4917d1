//! Bad input to every command: each case must fail with one clear printable line on stderr,
//! a non-zero exit, no panic, no output file, and its inputs untouched.

use crate::common::*;
use dv_tract::bundle::sha256_hex;
use std::path::Path;

#[test]
fn bad_input_fails_cleanly() {
    let t = tempfile::tempdir().unwrap();
    let p = |n: &str| t.path().join(n);
    let (l, r, g) = frame(0);
    let out = p("out.pfm");
    let o = s(&out);
    std::fs::write(p("garbage.png"), b"\x89PNG\r\n\x1a\nthis is not a png").unwrap();
    // Random bytes as a model (a fixed PCG-like sequence: reproducible, and full of control bytes).
    let noise: Vec<u8> = (0u32..4096)
        .map(|i| (i.wrapping_mul(2_654_435_761).rotate_left(13) >> 7) as u8)
        .collect();
    std::fs::write(p("random.bin"), &noise).unwrap();
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    std::io::Write::write_all(&mut gz, &noise).unwrap();
    std::fs::write(p("random.tgz"), gz.finish().unwrap()).unwrap();
    let png = std::fs::read(&l).unwrap();
    std::fs::write(p("truncated.png"), &png[..png.len() / 3]).unwrap();
    image::open(&l)
        .unwrap()
        .resize_exact(80, 64, image::imageops::FilterType::Nearest)
        .save(p("small.png"))
        .unwrap();
    image::RgbImage::new(8, 8).save(p("tiny.png")).unwrap();
    std::fs::create_dir(p("badmodel")).unwrap();
    std::fs::write(p("badmodel/model.toml"), "format = 1\nname = ").unwrap();
    // A copy of the bundle with one graph byte flipped: the checksum must catch it.
    std::fs::create_dir(p("tampered")).unwrap();
    for e in std::fs::read_dir(bundle_dir()).unwrap() {
        let e = e.unwrap();
        let mut b = std::fs::read(e.path()).unwrap();
        if e.file_name() == "aggregator.onnx" {
            let n = b.len() / 2;
            b[n] ^= 0x55;
        }
        std::fs::write(p("tampered").join(e.file_name()), b).unwrap();
    }
    // The bundle with a base aggregator graph that made tract's ONNX reader panic (found by
    // tests/fuzz), its checksum updated: a bad model file, not a crash.
    std::fs::create_dir(p("panicky")).unwrap();
    let graph = std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fuzz/regressions/graph/tract-onnx-panic-95861.onnx"),
    )
    .unwrap();
    let shipped = std::fs::read(bundle_dir().join("base_aggregator.onnx")).unwrap();
    for e in std::fs::read_dir(bundle_dir()).unwrap() {
        let e = e.unwrap();
        let mut b = std::fs::read(e.path()).unwrap();
        if e.file_name() == "base_aggregator.onnx" {
            b = graph.clone();
        } else if e.file_name() == "model.toml" {
            let toml = String::from_utf8(b).unwrap();
            let (old, new) = (sha256_hex(&shipped), sha256_hex(&graph));
            b = toml.replace(&old, &new).into_bytes();
        }
        std::fs::write(p("panicky").join(e.file_name()), b).unwrap();
    }
    let (ls, rs) = (s(&l), s(&r));
    let owned = |n: &str| s(&p(n)).to_string();
    let (garbage, truncated, small, tiny) = (
        owned("garbage.png"),
        owned("truncated.png"),
        owned("small.png"),
        owned("tiny.png"),
    );
    let (badmodel, tampered, cjpg, txt) = (owned("badmodel"), owned("tampered"), owned("c.jpg"), owned("out.txt"));
    let (random, random_tgz, panicky) = (owned("random.bin"), owned("random.tgz"), owned("panicky"));
    std::fs::write(p("bad.json"), r#"{"fx": 451.0, "cx0": 300, "cy": 250}"#).unwrap();
    std::fs::write(
        p("bad.yml"),
        "%YAML:1.0\n---\nK1: !!opencv-matrix\n   rows: 1\n   cols: 1\n   dt: d\n   data: [ 1. ]\n",
    )
    .unwrap();
    let (badcalib, badyaml, zpfm) = (owned("bad.json"), owned("bad.yml"), owned("z.pfm"));
    let (dir, gts, syn) = (s(t.path()), s(&g), synthetic());
    let syn = s(&syn);
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["infer", "/no/such/left.png", rs, "-o", o], "cannot open"),
        (vec!["infer", &garbage, rs, "-o", o], "cannot decode"),
        (vec!["infer", &truncated, rs, "-o", o], "cannot decode"),
        (vec!["infer", ls, &small, "-o", o], "one size"),
        (vec!["infer", &tiny, &tiny, "-o", o], "outside 16"),
        (vec!["infer", ls, rs, "-o", "/no/such/dir/out.pfm"], "does not exist"),
        (vec!["infer", ls, rs, "-o", ls], "refusing to overwrite an input"),
        (vec!["infer", ls, rs, "-o", &txt], "unknown output format"),
        (vec!["infer", ls, rs, "-o", dir], "is a directory"),
        (vec!["infer", ls, rs, "-o", o, "--color", &cjpg], "PNG"),
        (vec!["infer", ls, rs, "-o", o, "--bogus"], "unexpected argument"),
        (vec!["infer", ls, rs, "-o", o, "--preset", "fastest"], "unknown preset"),
        (vec!["infer", ls, rs, "-o", o, "--precision", "f8"], "unknown precision"),
        (vec!["infer", ls, rs, "-o", o, "--threads", "0"], "threads"),
        (
            vec!["infer", ls, rs, "-o", o, "--steps", "3", "--preset", "paper"],
            "--steps applies",
        ),
        (vec!["infer", ls, rs, "-o", o, "--max-disp", "500"], "up to 192"),
        (vec!["infer", ls, rs, "-o", o, "--memory-limit", "1"], "over the limit"),
        (vec!["infer", ls, rs, "-o", o, "--model", &badmodel], "model.toml"),
        (
            vec!["infer", ls, rs, "-o", o, "--model", &tampered],
            "checksum mismatch",
        ),
        (vec!["infer", ls, rs, "-o", o, "--model", gts], "archive"),
        (vec!["infer", ls, rs, "-o", o, "--model", &random], "not a bundle"),
        (vec!["infer", ls, rs, "-o", o, "--model", &panicky], "malformed graph"),
        (vec!["infer", ls, rs, "-o", o, "--model", &random_tgz], "not a bundle"),
        (
            vec!["infer", ls, rs, "-o", o, "--save-steps", dir, "--probe", "5000,1"],
            "outside the",
        ),
        (
            vec!["infer", ls, rs, "-o", o, "--save-steps", dir, "--probe", "x"],
            "X,Y",
        ),
        (
            vec!["infer", ls, rs, "-o", o, "--save-steps", dir, "--preset", "base"],
            "no DDIM steps",
        ),
        (vec!["eval", "--format", "kitti2015", syn], "image_2"),
        (vec!["eval", "--format", "synthetic", "/no/such/dir"], "not a folder"),
        (vec!["bench", "--size", "5x5"], "16 to 8192"),
        (vec!["bench", "--retain", "lots"], "neither `auto`"),
        (vec!["bench", "--threads", "2", "--thread-counts", "1"], "not both"),
        (vec!["bench", "--precision", "f32", "--precisions", "int8"], "not both"),
        (vec!["model", "check", "/no/such/bundle"], "cannot read"),
        (vec!["infer", ls, rs, "-o", o, "--depth", &zpfm], "need the rig"),
        (
            vec!["infer", ls, rs, "-o", o, "--calib", &badcalib, "--depth", &zpfm],
            "no number `baseline_meters`",
        ),
        (
            vec!["infer", ls, rs, "-o", o, "--calib", &garbage, "--depth", &zpfm],
            "calibration",
        ),
        (
            vec!["infer", ls, rs, "-o", o, "--calib", &badyaml, "--depth", &zpfm],
            "neither P1 and P2 nor Q",
        ),
        (
            vec![
                "infer",
                ls,
                rs,
                "-o",
                o,
                "--fx=-3",
                "--baseline",
                "0.1",
                "--depth",
                &zpfm,
            ],
            "positive",
        ),
        (
            vec![
                "infer",
                ls,
                rs,
                "-o",
                o,
                "--fx",
                "200",
                "--baseline",
                "0.1",
                "--points",
                &txt,
            ],
            ".ply",
        ),
        (vec!["infer", ls, rs, "-o", o, "--calib", &badcalib], "apply to --depth"),
    ];
    assert!(cases.len() >= 15);
    for (args, expect) in &cases {
        bad(args, &out, expect);
    }
}

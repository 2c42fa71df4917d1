//! `dv demo`, inference in every format (outputs read back and checked against `dv-tract` run
//! directly), evaluation and model tools. Bad input is `bad_input.rs`'s.

use crate::common::*;
use dv_tract::dv_core::metrics::{evaluate, Mean};
use std::path::Path;
use std::process::Command;

#[test]
fn demo_writes_pictures_and_scores_the_sample() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("demo");
    let o = ok(&["demo", "--out", s(&out)]);
    let text = String::from_utf8_lossy(&o.stdout);
    for f in [
        "left.png",
        "right.png",
        "disparity.pfm",
        "disparity_color.png",
        "ground_truth_color.png",
    ] {
        assert!(out.join(f).is_file(), "{f} missing; stdout:\n{text}");
    }
    // The printed EPE is the EPE of the written disparity against the sample's ground truth.
    let (w, h, d) = read_pfm(&out.join("disparity.pfm"));
    let (gw, gh, gt) = read_pfm(&root().join("dv-cli/assets/sample/disp.pfm"));
    assert_eq!((w, h), (gw, gh));
    let m = evaluate(&d, &gt, 192.0).unwrap();
    let printed: f64 = text
        .split("EPE ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no EPE in:\n{text}"));
    assert!(
        (printed - m.epe).abs() < 0.006,
        "printed {printed}, file gives {}",
        m.epe
    );
    let color = image::open(out.join("disparity_color.png")).unwrap();
    assert_eq!((color.width() as usize, color.height() as usize), (w, h + 20));
    // The real OAK-D pair: its depth, its picture, and its licence beside the images.
    let (rw, rh, rd) = read_pfm(&out.join("real_disparity.pfm"));
    assert_eq!((rw, rh), (640, 480));
    assert!(rd.iter().all(|v| v.is_finite() && *v >= 0.0));
    let licence = std::fs::read_to_string(out.join("real_LICENSE.txt")).unwrap();
    assert!(licence.contains("MIT License"), "{licence}");
    assert!(out.join("real_disparity_color.png").is_file() && out.join("real_left.png").is_file());
    let median: f64 = text
        .split("median depth ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no median depth in:\n{text}"));
    // An indoor room seen by a 7.5 cm-baseline camera: metres, not millimetres or kilometres.
    assert!((0.3..15.0).contains(&median), "median depth {median} m");
}

#[test]
fn infer_pfm_equals_dv_tract_bit_for_bit_and_png_is_kitti() {
    let t = tempfile::tempdir().unwrap();
    let (l, r, _) = frame(0);
    let pfm = t.path().join("d.pfm");
    let png = t.path().join("d.png");
    let color = t.path().join("c.png");
    let unc = t.path().join("u.pfm");
    ok(&[
        "infer",
        s(&l),
        s(&r),
        "-o",
        s(&pfm),
        "--color",
        s(&color),
        "--uncertainty",
        s(&unc),
    ]);
    ok(&["infer", s(&l), s(&r), "-o", s(&png)]);
    // The allocator policy changes where memory lives, never a bit of the result.
    let kept = t.path().join("kept.pfm");
    ok(&["infer", s(&l), s(&r), "-o", s(&kept), "--keep-heap"]);
    // Two threads split tract's matmuls, the volume (by channel) and the regression (by row)
    // into bands computed exactly as one band would be.
    let two = t.path().join("two.pfm");
    ok(&["infer", s(&l), s(&r), "-o", s(&two), "--threads", "2"]);
    let (w, h, d) = read_pfm(&pfm);
    let want = direct(&l, &r, Some(default_method().1), 0);
    assert_eq!((w, h), (160, 64));
    assert_eq!(
        d, want,
        "the binary must reproduce dv-tract exactly (same seed, same target)"
    );
    assert_eq!(read_pfm(&kept).2, d, "--keep-heap changed the disparity");
    assert_eq!(read_pfm(&two).2, d, "--threads 2 changed the disparity");
    let k = image::open(&png).unwrap().into_luma16();
    let max_err = k
        .pixels()
        .zip(&d)
        .map(|(p, v)| (p.0[0] as f32 / 256.0 - v).abs())
        .fold(0.0f32, f32::max);
    assert!(max_err <= 0.5 / 256.0 + 1e-6, "KITTI PNG off by {max_err}");
    // Outputs follow the umask like any tool's (0666 less the umask), not a temp file's 0600.
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::fs::PermissionsExt;
        let status = std::fs::read_to_string("/proc/self/status").unwrap();
        let umask = status
            .lines()
            .find_map(|l| l.strip_prefix("Umask:"))
            .map(|v| u32::from_str_radix(v.trim(), 8).unwrap())
            .expect("Umask in /proc/self/status");
        for f in [&pfm, &png, &color, &unc] {
            let mode = std::fs::metadata(f).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o666 & !umask, "{} has mode {mode:o}", f.display());
        }
    }
    let (_, _, u) = read_pfm(&unc);
    assert!(u.iter().all(|v| v.is_finite() && *v >= 0.0));
    assert!(u.iter().any(|v| *v > 0.0));
    let c = image::open(&color).unwrap();
    assert_eq!((c.width(), c.height()), (160, 64 + 20));
}

#[test]
fn save_steps_writes_every_step_and_its_filter_entropy() {
    let t = tempfile::tempdir().unwrap();
    let (l, r, _) = frame(1);
    let out = t.path().join("d.pfm");
    let steps = t.path().join("steps");
    // Without integration the frame's answer is the last step's, so the two files must agree.
    let args = ["infer", s(&l), s(&r), "-o", s(&out), "--save-steps", s(&steps)];
    let acv = ["--preset", "acvnet-sceneflow"];
    ok(&[&args[..], &acv, &["--probe", "40,30", "--no-integration"]].concat());
    let (w, h, last) = read_pfm(&steps.join("step_4_disparity.pfm"));
    assert_eq!((w, h), (160, 64));
    assert_eq!(read_pfm(&out).2, last);
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(steps.join("steps.json")).unwrap()).unwrap();
    assert_eq!(doc["probe"], serde_json::json!([40, 30]));
    let st = doc["steps"].as_array().unwrap();
    let ts: Vec<i64> = st.iter().map(|x| x["t"].as_i64().unwrap()).collect();
    assert_eq!(ts, [999, 799, 599, 399, 199]); // DESIGN §1.1, S = 5
    let max = (dv_tract::LEVELS as f64).ln();
    for x in st {
        let (mean, probe) = (
            x["mean_entropy"].as_f64().unwrap(),
            x["probe_entropy"].as_f64().unwrap(),
        );
        assert!(
            (0.0..=max + 1e-6).contains(&mean) && (0.0..=max + 1e-6).contains(&probe),
            "{x}"
        );
        let f: Vec<f64> = x["probe_filter"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(f.len(), dv_tract::LEVELS);
        assert!(f.iter().all(|v| (0.0..=1.0).contains(v)));
        // The entropy recomputed here from the recorded filter column.
        let sum: f64 = f.iter().sum();
        let hh: f64 = f
            .iter()
            .filter(|&&v| v > 0.0)
            .map(|v| -(v / sum) * (v / sum).ln())
            .sum();
        assert!((hh - probe).abs() < 1e-4, "{hh} vs {probe}");
        let u = read_pfm(&steps.join(format!("step_{}_uncertainty.pfm", x["index"]))).2;
        assert!((x["probe_uncertainty"].as_f64().unwrap() - f64::from(u[30 * 160 + 40])).abs() < 1e-5);
    }
    // `--steps N` alone: the acvnet-sceneflow schedule with N steps, whatever the default preset.
    let two = t.path().join("two");
    ok(&[&args[..5], &["--save-steps", s(&two), "--steps", "2"]].concat());
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(two.join("steps.json")).unwrap()).unwrap();
    let ts: Vec<i64> = doc["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x["t"].as_i64().unwrap())
        .collect();
    assert_eq!(ts, [999, 499]); // DESIGN §1.1, S = 2
}

#[test]
fn base_preset_and_seeds() {
    let t = tempfile::tempdir().unwrap();
    let (l, r, _) = frame(1);
    let base = t.path().join("base.pfm");
    ok(&["infer", s(&l), s(&r), "-o", s(&base), "--preset", "base"]);
    assert_eq!(read_pfm(&base).2, direct(&l, &r, None, 0));
    // Same seed: identical bytes; another seed: a different result (the paper preset starts
    // from noise).
    let a = t.path().join("a.pfm");
    let b = t.path().join("b.pfm");
    let c = t.path().join("c.pfm");
    ok(&["infer", s(&l), s(&r), "-o", s(&a), "--preset", "paper", "--seed", "5"]);
    ok(&["infer", s(&l), s(&r), "-o", s(&b), "--preset", "paper", "--seed", "5"]);
    ok(&["infer", s(&l), s(&r), "-o", s(&c), "--preset", "paper", "--seed", "6"]);
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert_ne!(std::fs::read(&a).unwrap(), std::fs::read(&c).unwrap());
}

#[test]
fn metric_depth_and_points_on_a_real_pair() {
    let t = tempfile::tempdir().unwrap();
    let p = |n: &str| t.path().join(n);
    let (l, r) = oakd("desk");
    let calib = root().join("tests/data/oakd/stereodemo_calibration.json");
    let (disp, zpfm, zpng, ply) = (p("d.pfm"), p("z.pfm"), p("z.png"), p("c.ply"));
    let base = ["infer", s(&l), s(&r), "-o", s(&disp), "--calib", s(&calib)];
    ok(&[&base[..], &["--depth", s(&zpfm), "--points", s(&ply)]].concat());
    ok(&[&base[..], &["--depth", s(&zpng), "--max-uncertainty", "2"]].concat());
    let (w, h, d) = read_pfm(&disp);
    let (_, _, z) = read_pfm(&zpfm);
    assert_eq!((w, h, z.len()), (640, 480, d.len()));
    // Depth is fx·B / d (cx0 = cx1 in this calibration) wherever d > 0, 0 elsewhere.
    let fb = 451.034_454_345_703_1_f64 * 0.075;
    for (&zi, &di) in z.iter().zip(&d) {
        let want = if di > 0.0 { (fb / di as f64) as f32 } else { 0.0 };
        assert!((zi - want).abs() <= 1e-5 * want.max(1.0), "z {zi} for d {di}");
    }
    // An indoor desk scene: most known depths between 0.3 and 10 m.
    let known: Vec<f32> = z.iter().copied().filter(|&v| v > 0.0).collect();
    let near_far = known.iter().filter(|&&v| (0.3..10.0).contains(&v)).count();
    assert!(
        near_far * 10 > known.len() * 9,
        "{near_far} of {} in range",
        known.len()
    );
    // The 16-bit PNG holds millimetres; --max-uncertainty only removes pixels.
    let mm = image::open(&zpng).unwrap().into_luma16();
    assert_eq!((mm.width(), mm.height()), (640, 480));
    let mut dropped = 0;
    for (px, &zi) in mm.pixels().zip(&z) {
        let v = px.0[0];
        if v == 0 {
            dropped += (zi > 0.0 && zi < 65.0) as usize;
        } else {
            assert!(
                (v as f32 - zi * 1000.0).abs() <= 0.5 + 1e-3 * zi * 1000.0,
                "{v} mm for {zi} m"
            );
        }
    }
    assert!(dropped > 0, "--max-uncertainty 2 dropped nothing");
    // The cloud: one point per known pixel, z = depth, colours of the (grey) left image.
    let pts = read_ply(&ply);
    assert_eq!(pts.len(), known.len());
    assert!(pts
        .iter()
        .all(|(q, c)| q[2] > 0.0 && q.iter().all(|v| v.is_finite()) && c[0] == c[1] && c[1] == c[2]));
}

#[test]
fn calibration_files_in_every_form_give_the_same_depth() {
    let t = tempfile::tempdir().unwrap();
    let p = |n: &str| t.path().join(n);
    let (l, r, _) = frame(0);
    // One rig four ways: fx 200 px, baseline 0.1 m, cx0 = cx1 = 80 (the image centre).
    std::fs::write(
        p("rig.json"),
        r#"{"fx": 200, "fy": 200, "cx0": 80, "cx1": 80, "cy": 32, "baseline_meters": 0.1}"#,
    )
    .unwrap();
    let yaml = "%YAML:1.0\n---\nP1: !!opencv-matrix\n   rows: 3\n   cols: 4\n   dt: d\n   data: [ 200., 0., 80., 0., 0., 200., 32., 0., 0., 0., 1., 0. ]\nP2: !!opencv-matrix\n   rows: 3\n   cols: 4\n   dt: d\n   data: [ 200., 0., 80., -20000., 0., 200., 32., 0., 0., 0., 1., 0. ]\n";
    std::fs::write(p("rig.yml"), yaml).unwrap();
    let xml = "<?xml version=\"1.0\"?>\n<opencv_storage>\n<Q type_id=\"opencv-matrix\">\n  <rows>4</rows>\n  <cols>4</cols>\n  <dt>d</dt>\n  <data>\n    1. 0. 0. -80. 0. 1. 0. -32. 0. 0. 0. 200. 0. 0. 10. 0.</data></Q>\n</opencv_storage>\n";
    std::fs::write(p("rig.xml"), xml).unwrap();
    let run = |extra: &[&str], out: &str| -> Vec<f32> {
        let o = p(out);
        ok(&[
            &["infer", s(&l), s(&r), "-o", s(&p("d.pfm")), "--depth", s(&o)][..],
            extra,
        ]
        .concat());
        read_pfm(&o).2
    };
    let (json, yml, xmlp) = (p("rig.json"), p("rig.yml"), p("rig.xml"));
    let want = run(&["--calib", s(&json)], "a.pfm");
    assert!(want.iter().any(|&v| v > 0.0));
    let same = |got: Vec<f32>, what: &str| {
        assert_eq!(got.len(), want.len());
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() <= 1e-6 * b.max(1.0), "{what}: {a} vs {b}");
        }
    };
    // The YAML's baseline is in millimetres (P2[0][3] = −fx·100 mm).
    same(
        run(&["--calib", s(&yml), "--baseline-scale", "0.001"], "b.pfm"),
        "P1/P2",
    );
    same(run(&["--calib", s(&xmlp)], "c.pfm"), "Q");
    same(run(&["--fx", "200", "--baseline", "0.1"], "e.pfm"), "--fx");
}

#[test]
fn jpeg_ppm_and_grayscale_inputs() {
    let t = tempfile::tempdir().unwrap();
    let (l, r, _) = frame(2);
    let (li, ri) = (image::open(&l).unwrap(), image::open(&r).unwrap());
    for ext in ["jpg", "ppm", "pgm"] {
        let (lp, rp) = (t.path().join(format!("l.{ext}")), t.path().join(format!("r.{ext}")));
        if ext == "pgm" {
            li.to_luma8().save(&lp).unwrap();
            ri.to_luma8().save(&rp).unwrap();
        } else {
            li.to_rgb8().save(&lp).unwrap();
            ri.to_rgb8().save(&rp).unwrap();
        }
        let out = t.path().join(format!("{ext}.pfm"));
        ok(&["infer", s(&lp), s(&rp), "-o", s(&out), "--preset", "base"]);
        let (w, h, d) = read_pfm(&out);
        assert_eq!((w, h), (160, 64));
        assert!(d.iter().all(|v| v.is_finite()));
        if ext == "ppm" {
            // PPM is lossless: the same pixels as the PNG, so the same disparity.
            assert_eq!(d, direct(&l, &r, None, 0));
        }
    }
}

#[test]
fn eval_json_equals_dv_tract_and_compare_runs_three_methods() {
    let o = ok(&[
        "eval",
        "--format",
        "synthetic",
        s(&synthetic()),
        "--json",
        "--preset",
        "base",
    ]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    let frames = v["methods"][0]["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 3);
    let mut mean = Mean::default();
    for (i, f) in frames.iter().enumerate() {
        let (l, r, g) = frame(i);
        let (_, _, gt) = read_pfm(&g);
        let m = evaluate(&direct(&l, &r, None, 0), &gt, 192.0).unwrap();
        mean.add(&m);
        assert_eq!(f["name"], format!("{i:04}"));
        assert_eq!(f["epe"].as_f64().unwrap(), m.epe);
        assert_eq!(f["bad3"].as_f64().unwrap(), m.bad3);
        assert_eq!(f["d1"].as_f64().unwrap(), m.d1);
    }
    let got = v["methods"][0]["mean"]["epe"].as_f64().unwrap();
    assert!((got - mean.mean().epe).abs() < 1e-12);

    let t = tempfile::tempdir().unwrap();
    let maps = t.path().join("maps");
    let o = ok(&[
        "eval",
        "--format",
        "synthetic",
        s(&synthetic()),
        "--compare",
        "--limit",
        "1",
        "--error-maps",
        s(&maps),
    ]);
    let text = String::from_utf8_lossy(&o.stdout);
    let (preset, _) = default_method();
    for m in ["== base", "== no-iteration", &format!("== {preset}"), "mean of 1"] {
        assert!(text.contains(m), "{m} missing:\n{text}");
    }
    assert!(maps.join("0000_base.png").is_file());
    assert!(maps.join(format!("0000_{preset}.png")).is_file());
}

#[test]
fn eval_skips_a_broken_frame_and_exits_3() {
    let t = tempfile::tempdir().unwrap();
    for i in 0..2 {
        let d = t.path().join(format!("{i:04}"));
        std::fs::create_dir(&d).unwrap();
        let (l, r, g) = frame(i);
        std::fs::copy(l, d.join("left.png")).unwrap();
        std::fs::copy(r, d.join("right.png")).unwrap();
        let mut gt = std::fs::read(g).unwrap();
        if i == 1 {
            gt.truncate(gt.len() / 2); // truncated PFM
        }
        std::fs::write(d.join("disp.pfm"), gt).unwrap();
    }
    let o = dv(&[
        "eval",
        "--format",
        "synthetic",
        s(t.path()),
        "--preset",
        "base",
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(3), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert_eq!(v["methods"][0]["frames"].as_array().unwrap().len(), 1);
    let failed = &v["methods"][0]["failed"][0];
    assert_eq!(failed["name"], "0001");
    assert!(failed["error"].as_str().unwrap().contains("truncated"), "{failed}");
}

#[test]
fn model_info_check_convert_and_nnef_inference() {
    let o = ok(&["model", "info"]);
    let info = String::from_utf8_lossy(&o.stdout);
    assert!(info.contains("gwcnet-lite-dv"), "{info}");
    // The shipped int8 variants are the aggregators'; the encoder stays f32 (models/quantize.py).
    assert!(
        info.contains("int8 (base_aggregator.onnx, aggregator.onnx; encoder.onnx runs f32)"),
        "{info}"
    );
    let o = ok(&["model", "check", s(&bundle_dir())]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("ok  f32") && text.contains("ok  int8"), "{text}");

    let t = tempfile::tempdir().unwrap();
    let nnef = t.path().join("nnef");
    ok(&["model", "convert", s(&bundle_dir()), s(&nnef), "--size", "160x64"]);
    assert!(nnef.join("aggregator.160x64.nnef.tgz").is_file());
    let tgz = t.path().join("nnef.tgz");
    ok(&["model", "convert", s(&bundle_dir()), s(&tgz), "--size", "160x64,64x64"]);
    // NNEF graphs give the ONNX result bit for bit, with every layer in tract (tract plans the
    // same ops either way) and by default (dv-core finds the same layers in the decluttered
    // NNEF graphs, where the skip conv is a matrix product); both within rounding of the
    // in-process pipeline.
    let (l, r, _) = frame(0);
    let want = direct(&l, &r, Some(default_method().1), 0);
    for layers in [&["--layers-in-graph"][..], &[]] {
        let onnx = t.path().join("o.pfm");
        ok(&[&["infer", s(&l), s(&r), "-o", s(&onnx)][..], layers].concat());
        let onnx = read_pfm(&onnx).2;
        for m in [&nnef, &tgz] {
            let out = t.path().join("n.pfm");
            ok(&[&["infer", s(&l), s(&r), "-o", s(&out), "--model", s(m)][..], layers].concat());
            let got = read_pfm(&out).2;
            assert_eq!(got, onnx, "NNEF bundle {} {layers:?}", m.display());
            assert_eq!(got.len(), want.len());
            let mean = got
                .iter()
                .zip(&want)
                .map(|(a, b)| f64::from((a - b).abs()))
                .sum::<f64>()
                / want.len() as f64;
            assert!(
                mean < 1e-3,
                "NNEF bundle {} {layers:?}: mean |Δ| {mean} px",
                m.display()
            );
            std::fs::remove_file(&out).unwrap();
        }
    }
    // A size the NNEF bundle was not converted for is a clear error.
    let small = t.path().join("small.png");
    image::open(&l).unwrap().crop_imm(0, 0, 96, 64).save(&small).unwrap();
    let o = dv(&[
        "infer",
        s(&small),
        s(&small),
        "-o",
        s(&t.path().join("x.pfm")),
        "--model",
        s(&nnef),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("padded sizes 160x64 only"));
    // An NNEF bundle is not converted again.
    assert!(!dv(&["model", "convert", s(&nnef), s(&t.path().join("again"))])
        .status
        .success());
    // Converting onto an existing folder is refused.
    let o = dv(&["model", "convert", s(&bundle_dir()), s(&nnef)]);
    assert!(!o.status.success());
}

#[test]
fn bench_reports_every_stage() {
    // One frame of 64×32 per setting, `extra` appended; the JSON rows.
    let bench = |extra: &[&str]| -> Vec<serde_json::Value> {
        let mut args = vec!["bench", "--size", "64x32", "--runs", "1", "--json"];
        args.extend_from_slice(extra);
        let v: serde_json::Value = serde_json::from_slice(&ok(&args).stdout).expect("json");
        v["results"].as_array().unwrap().clone()
    };
    let rows = bench(&["--precisions", "f32,int8"]);
    assert_eq!(rows.len(), 2);
    for r in &rows {
        for k in [
            "encoder_ms",
            "volume_ms",
            "base_ms",
            "pass_ms",
            "regress_ms",
            "frame_ms",
        ] {
            assert!(r[k].as_f64().unwrap() > 0.0, "{k} in {r}");
        }
        // The regressions are part of the sampler's time outside its graph runs.
        let (regress, sampler_outside) = (
            r["regress_ms"].as_f64().unwrap(),
            r["sampler_outside_ms"].as_f64().unwrap(),
        );
        assert!(regress <= sampler_outside + 1e-3, "{r}");
        assert_eq!(r["passes"], default_method().1.steps);
        assert!(r["peak_rss_mb"].as_f64().unwrap() > 1.0);
        // By default a frame this small may keep its freed tensors with float graphs (its
        // estimate leaves almost all of the 150 MB peak), never with int8 ones.
        assert_eq!(r["retain"], "auto", "{r}");
        let budget = r["retain_budget_mb"].as_u64().unwrap();
        match r["precision"].as_str() {
            Some("int8") => assert_eq!(budget, 0, "{r}"),
            _ => assert!(budget > 100, "{r}"),
        }
    }
    let fixed = bench(&["--precisions", "f32", "--retain", "0"]);
    assert_eq!(fixed[0]["retain_budget_mb"], 0, "{fixed:?}");
    // The one-setting options bench that setting (they were once ignored for the lists'
    // defaults: `--threads 2` ran one thread).
    let one = bench(&["--threads", "2", "--precision", "f32"]);
    assert_eq!(one.len(), 1, "{one:?}");
    assert_eq!(
        (&one[0]["threads"], &one[0]["precision"]),
        (&2.into(), &"f32".into()),
        "{one:?}"
    );
    // Every method option reaches the child that runs the setting (`--no-renewal` and
    // `--no-integration` once did not).
    let ablated = bench(&[
        "--preset",
        "acvnet-sceneflow",
        "--no-renewal",
        "--no-integration",
        "--seed",
        "7",
    ]);
    assert_eq!(
        ablated[0]["method"], "acvnet-sceneflow-no-renewal-no-integration",
        "{ablated:?}"
    );
    let lists = bench(&["--thread-counts", "1,2", "--precisions", "f32"]);
    let threads: Vec<_> = lists.iter().map(|r| r["threads"].as_u64()).collect();
    assert_eq!(threads, [Some(1), Some(2)], "{lists:?}");
}

#[test]
fn committed_nnef_bundle_is_the_conversion_of_the_onnx_bundle() {
    // The drone build embeds models/bundle-nnef: it must be exactly what `dv model convert`
    // makes of models/bundle today (conversion is deterministic), or the two builds differ.
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("nnef");
    ok(&["model", "convert", s(&bundle_dir()), s(&out)]);
    let committed = root().join("models/bundle-nnef");
    let names = |d: &Path| {
        let mut v: Vec<_> = std::fs::read_dir(d).unwrap().map(|e| e.unwrap().file_name()).collect();
        v.sort();
        v
    };
    assert_eq!(names(&out), names(&committed));
    for n in names(&out) {
        assert!(
            std::fs::read(out.join(&n)).unwrap() == std::fs::read(committed.join(&n)).unwrap(),
            "{n:?} differs: run `dv model convert models/bundle models/bundle-nnef` again"
        );
    }
}

/// Writes a KITTI 16-bit disparity PNG (value = d·256, 0 = unknown) from a PFM.
fn kitti_gt(pfm: &Path, out: &Path) {
    let (w, h, d) = read_pfm(pfm);
    let px: Vec<u16> = d
        .iter()
        .map(|v| {
            if v.is_finite() && *v > 0.0 {
                (v * 256.0).round().min(65535.0) as u16
            } else {
                0
            }
        })
        .collect();
    image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w as u32, h as u32, px)
        .unwrap()
        .save(out)
        .unwrap();
}

#[test]
fn eval_reads_every_dataset_layout() {
    // One synthetic frame laid out as each benchmark stores it; every format must find it,
    // and the PFM layouts must score it exactly as the synthetic layout does.
    let t = tempfile::tempdir().unwrap();
    let (l, r, g) = frame(0);
    let put = |rel: &str, src: &Path| {
        let p = t.path().join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        // A KITTI layout stores its ground truth as a 16-bit PNG.
        if rel.ends_with(".png") && src == g.as_path() {
            kitti_gt(src, &p);
        } else {
            std::fs::copy(src, &p).unwrap();
        }
    };
    // (left, right, ground truth) as each benchmark names them.
    let layouts = [
        [
            "mb/trainingQ/Scene/im0.png",
            "mb/trainingQ/Scene/im1.png",
            "mb/trainingQ/Scene/disp0GT.pfm",
        ],
        [
            "eth/two_view_training/scene1/im0.png",
            "eth/two_view_training/scene1/im1.png",
            "eth/two_view_training_gt/scene1/disp0GT.pfm",
        ],
        [
            "sf/frames_cleanpass/TEST/A/0000/left/0006.png",
            "sf/frames_cleanpass/TEST/A/0000/right/0006.png",
            "sf/disparity/TEST/A/0000/left/0006.pfm",
        ],
        [
            "k15/training/image_2/000000_10.png",
            "k15/training/image_3/000000_10.png",
            "k15/training/disp_occ_0/000000_10.png",
        ],
        [
            "k12/colored_0/000000_10.png",
            "k12/colored_1/000000_10.png",
            "k12/disp_occ/000000_10.png",
        ],
        ["syn/0000/left.png", "syn/0000/right.png", "syn/0000/disp.pfm"],
    ];
    for [lp, rp, gp] in layouts {
        put(lp, &l);
        put(rp, &r);
        put(gp, &g);
    }
    let epe = |format: &str, dir: &Path| -> f64 {
        let o = ok(&["eval", "--format", format, s(dir), "--json", "--preset", "base"]);
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let frames = v["methods"][0]["frames"].as_array().unwrap();
        assert_eq!(frames.len(), 1, "{format}: {v}");
        frames[0]["epe"].as_f64().unwrap()
    };
    let want = epe("synthetic", &t.path().join("syn"));
    for (format, dir) in [
        ("middlebury", "mb"),
        ("eth3d", "eth/two_view_training"),
        ("sceneflow", "sf"),
    ] {
        assert_eq!(epe(format, &t.path().join(dir)), want, "{format}");
    }
    // KITTI ground truth is quantised to 1/256 px: within 1/512 px of the PFM's EPE.
    for (format, dir) in [("kitti2015", "k15"), ("kitti2012", "k12")] {
        let e = epe(format, &t.path().join(dir));
        assert!((e - want).abs() < 1.0 / 512.0 + 1e-9, "{format}: {e} vs {want}");
    }
}

#[test]
fn closed_stdout_ends_quietly() {
    // `dv model info | head -1`: the reader goes away; dv must not panic.
    use std::process::Stdio;
    let mut child = Command::new(env!("CARGO_BIN_EXE_dv"))
        .args(["model", "info"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take()); // close the read end before dv writes
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
}

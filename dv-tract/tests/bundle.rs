//! Bad bundles give distinct, named errors (never panics); good ones load from a folder, a
//! tar, a tar.gz and bytes.

use dv_tract::{Bundle, Error, Image, Options, Pipeline, Precision};
use std::collections::BTreeMap;
use std::path::PathBuf;

fn shipped() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/bundle")
}

fn files() -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(shipped())
        .expect("models/bundle")
        .map(|e| {
            let p = e.expect("entry").path();
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read(&p).expect("read"),
            )
        })
        .collect()
}

fn sha(data: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(data).iter().map(|b| format!("{b:02x}")).collect()
}

/// Replaces a file and fixes its checksum in model.toml, so the *content* check is what fails.
fn with_file(name: &str, data: Vec<u8>) -> BTreeMap<String, Vec<u8>> {
    let mut f = files();
    let toml = String::from_utf8(f["model.toml"].clone()).unwrap();
    let toml = toml.replace(&sha(&f[name]), &sha(&data));
    f.insert(name.into(), data);
    f.insert("model.toml".into(), toml.into_bytes());
    f
}

fn with_toml(edit: impl Fn(String) -> String) -> BTreeMap<String, Vec<u8>> {
    let mut f = files();
    let toml = edit(String::from_utf8(f["model.toml"].clone()).unwrap());
    f.insert("model.toml".into(), toml.into_bytes());
    f
}

#[test]
fn loads_folder_archives_and_bytes() {
    let b = Bundle::load(shipped()).expect("folder");
    assert_eq!(b.manifest().levels, 48);
    let dir = tempfile::tempdir().unwrap();
    let tar_path = dir.path().join("bundle.tar");
    {
        let mut ar = tar::Builder::new(std::fs::File::create(&tar_path).unwrap());
        ar.append_dir_all("bundle", shipped()).unwrap();
        ar.finish().unwrap();
    }
    assert!(Bundle::load(&tar_path).is_ok(), "tar");
    let tgz = dir.path().join("bundle.tgz");
    {
        let gz = flate2::write::GzEncoder::new(std::fs::File::create(&tgz).unwrap(), flate2::Compression::fast());
        let mut ar = tar::Builder::new(gz);
        ar.append_dir_all(".", shipped()).unwrap();
        ar.into_inner().unwrap().finish().unwrap();
    }
    assert!(Bundle::load(&tgz).is_ok(), "tar.gz");
    assert!(Bundle::from_bytes(&std::fs::read(&tgz).unwrap()).is_ok(), "bytes");
}

#[test]
fn bad_bundles_are_named_errors() {
    type Case = (&'static str, BTreeMap<String, Vec<u8>>, fn(&Error) -> bool);
    let cases: Vec<Case> = vec![
        (
            "missing graph",
            {
                let mut f = files();
                f.remove("aggregator.onnx");
                f
            },
            |e| matches!(e, Error::MissingFile(n) if n == "aggregator.onnx"),
        ),
        (
            "missing manifest",
            {
                let mut f = files();
                f.remove("model.toml");
                f
            },
            |e| matches!(e, Error::MissingFile(_)),
        ),
        (
            "checksum",
            {
                let mut f = files();
                f.get_mut("encoder.onnx").unwrap()[100] ^= 1;
                f
            },
            |e| matches!(e, Error::Checksum { file, .. } if file == "encoder.onnx"),
        ),
        ("format 2", with_toml(|t| t.replace("format = 1", "format = 2")), |e| {
            matches!(e, Error::UnsupportedFormat(2))
        }),
        ("garbage toml", with_toml(|_| "this is = = not toml".into()), |e| {
            matches!(e, Error::Manifest(_))
        }),
        (
            "channels",
            with_toml(|t| t.replace("channels = 16", "channels = 17")),
            |e| matches!(e, Error::Inconsistent(_)),
        ),
        ("levels", with_toml(|t| t.replace("levels = 48", "levels = 32")), |e| {
            matches!(e, Error::Inconsistent(_))
        }),
        (
            "preset",
            with_toml(|t| {
                let line = t
                    .lines()
                    .find(|l| l.starts_with("default_preset = "))
                    .expect("default_preset");
                t.replace(line, "default_preset = \"fast\"")
            }),
            |e| matches!(e, Error::Inconsistent(_)),
        ),
        (
            "nan bias",
            {
                let mut b = files()["time_bias.bin"].clone();
                b[4 * 777..4 * 778].copy_from_slice(&f32::NAN.to_le_bytes());
                with_file("time_bias.bin", b)
            },
            |e| matches!(e, Error::TimeBias { .. }),
        ),
        (
            "short bias",
            {
                let b = files()["time_bias.bin"][..1000].to_vec();
                with_file("time_bias.bin", b)
            },
            |e| matches!(e, Error::TimeBias { .. }),
        ),
    ];
    for (what, f, ok) in cases {
        let e = Bundle::from_files(f).expect_err(what);
        assert!(ok(&e), "{what}: unexpected {e:?}");
        assert!(!e.to_string().is_empty());
    }
    assert!(matches!(
        Bundle::from_bytes(b"not an archive at all"),
        Err(Error::Archive(_))
    ));
    assert!(matches!(Bundle::load("/nonexistent/bundle"), Err(Error::Io { .. })));
}

#[test]
fn corrupt_graphs_fail_at_pipeline_build() {
    let enc = files()["encoder.onnx"].clone();
    for (what, data) in [
        ("truncated", enc[..enc.len() / 2].to_vec()),
        ("garbage", vec![0x42u8; 4096]),
    ] {
        let b = Bundle::from_files(with_file("encoder.onnx", data)).expect("checksums fixed up");
        let e = Pipeline::new(b, Options::default()).err().expect(what);
        assert!(
            matches!(&e, Error::Graph { file, .. } if file == "encoder.onnx"),
            "{what}: {e:?}"
        );
    }
}

#[test]
fn bad_inputs_are_refused_before_work() {
    let mut p = Pipeline::new(
        Bundle::load(shipped()).unwrap(),
        Options {
            memory: dv_tract::MemoryPolicy {
                limit_mb: 64,
                ..Default::default()
            },
            ..Options::default()
        },
    )
    .unwrap();
    let cfg = p.bundle().default_config();
    let px = vec![0u8; 64 * 32 * 3];
    let a = Image::new(64, 32, &px);
    let b = Image::new(32, 64, &px);
    assert!(matches!(p.run(&a, &b, &cfg, 0), Err(Error::Input(_))), "size mismatch");
    let short = Image::new(64, 32, &px[..100]);
    assert!(
        matches!(p.run(&short, &short, &cfg, 0), Err(Error::Input(_))),
        "not RGB"
    );
    let tiny = Image::new(8, 8, &px[..192]);
    assert!(
        matches!(p.run(&tiny, &tiny, &cfg, 0), Err(Error::Input(_))),
        "too small"
    );
    let huge = Image::new(100_000, 32, &px);
    assert!(
        matches!(p.run(&huge, &huge, &cfg, 0), Err(Error::Input(_))),
        "absurd size"
    );
    let big_px = vec![0u8; 2048 * 1024 * 3];
    let big = Image::new(2048, 1024, &big_px);
    assert!(
        matches!(p.run(&big, &big, &cfg, 0), Err(Error::MemoryLimit { .. })),
        "memory limit"
    );
    let mut bad_cfg = cfg.clone();
    bad_cfg.steps = 0;
    assert!(matches!(p.run(&a, &a, &bad_cfg, 0), Err(Error::Core(_))), "config");
    assert!(p.run(&a, &a, &cfg, 0).is_ok(), "a good pair still runs");
}

#[test]
fn retain_budget_is_the_room_left_under_the_peak() {
    let p = Pipeline::new(Bundle::load(shipped()).unwrap(), Options::default()).unwrap();
    let peak = 150usize << 20;
    let room = |w, h| p.retain_budget(w, h, peak);
    // 640×480: the estimate alone (197 MB) is past 150 MB, so nothing is retained.
    assert_eq!(room(640, 480), 0);
    // 320×240: exactly the peak less the estimate and the resident base.
    let (pw, ph) = p.padded_size(320, 240);
    assert_eq!((pw, ph), (320, 240));
    let want = peak - p.memory_estimate(pw, ph) - dv_tract::pipeline::RESIDENT_BASE;
    assert_eq!(room(320, 240), want);
    assert!(want > 50 << 20, "{want}");
    // Never more for a larger frame; padding counts (317×239 runs as 320×240).
    assert!(room(160, 128) > room(320, 240) && room(480, 352) < room(320, 240));
    assert_eq!(room(317, 239), room(320, 240));
    // Absurd sizes saturate instead of overflowing.
    assert_eq!(room(usize::MAX, usize::MAX), 0);
    assert_eq!(p.memory_estimate(usize::MAX, usize::MAX), usize::MAX);
    // int8 graphs hold more than the float estimate: never any room.
    let int8 = Options {
        precision: Precision::Int8,
        ..Options::default()
    };
    let q = Pipeline::new(Bundle::load(shipped()).unwrap(), int8).unwrap();
    assert_eq!(q.retain_budget(320, 240, peak), 0);
}

#[test]
fn int8_uses_each_graphs_int8_variant_where_the_bundle_has_one() {
    let shipped_b = Bundle::load(shipped()).unwrap();
    // The reference bundle ships int8 aggregators and an f32 encoder (models/quantize.py).
    assert_eq!(shipped_b.int8_graphs(), ["base_aggregator.onnx", "aggregator.onnx"]);
    assert_eq!(shipped_b.graph_file("encoder.onnx", Precision::Int8), "encoder.onnx");
    assert_eq!(
        shipped_b.graph_file("aggregator.onnx", Precision::Int8),
        "aggregator.int8.onnx"
    );
    assert_eq!(
        shipped_b.graph_file("aggregator.onnx", Precision::F32),
        "aggregator.onnx"
    );

    let (w, h) = (64, 32);
    let px: Vec<u8> = (0..w * h * 3).map(|i| ((i * 2654435761usize) >> 13) as u8).collect();
    let img = Image::new(w, h, &px);
    let base = |files: BTreeMap<String, Vec<u8>>, precision| {
        let options = Options {
            precision,
            ..Options::default()
        };
        let mut p = Pipeline::new(Bundle::from_files(files).unwrap(), options).unwrap();
        p.run_base(&img, &img).unwrap().disparity
    };
    let f32_base = base(files(), Precision::F32);
    // With the base aggregator's int8 file the base network's answer changes …
    assert_ne!(base(files(), Precision::Int8), f32_base, "int8 base graph not used");
    // … and without it, int8 runs the f32 encoder and base: the same bits as f32.
    let mut no_base_int8 = files();
    no_base_int8.remove("base_aggregator.int8.onnx");
    assert_eq!(base(no_base_int8.clone(), Precision::Int8), f32_base);

    // No int8 variant at all: a clear error, not a missing-file one per graph.
    no_base_int8.remove("aggregator.int8.onnx");
    let options = Options {
        precision: Precision::Int8,
        ..Options::default()
    };
    let e = Pipeline::new(Bundle::from_files(no_base_int8).unwrap(), options)
        .err()
        .expect("int8 without int8 graphs");
    assert!(matches!(&e, Error::Input(m) if m.contains("no int8 graphs")), "{e:?}");
}

#[test]
fn default_renewal_integration_and_steps_shape_the_default_config() {
    use dv_tract::dv_core::{Config, Preset};
    // The manifest with `preset` as default_preset and `extra` lines instead of its own
    // default_renewal / default_integration / default_steps.
    let set = |preset: &str, extra: &str| {
        with_toml(|t| {
            let kept: Vec<String> = t
                .lines()
                .filter(|l| {
                    !["default_renewal", "default_integration", "default_steps"]
                        .iter()
                        .any(|k| l.starts_with(k))
                })
                .map(|l| match l.starts_with("default_preset = ") {
                    true => format!("default_preset = \"{preset}\"\n{extra}"),
                    false => l.to_string(),
                })
                .collect();
            kept.join("\n") + "\n"
        })
    };
    let acv = Preset::AcvnetSceneflow;
    // Neither key (older bundles): the preset as the paper gives it.
    let on = Bundle::from_files(set("igev-kitti15", "")).unwrap();
    assert!(on.manifest().default_renewal && on.manifest().default_integration);
    assert_eq!(on.default_config(), Preset::IgevKitti15.config());
    assert_eq!(on.default_name(), "igev-kitti15");
    let off = Bundle::from_files(set("igev-kitti15", "default_renewal = false")).unwrap();
    assert_eq!(off.default_config(), Preset::IgevKitti15.config().without_renewal());
    assert_eq!(off.default_name(), "igev-kitti15-no-renewal");
    let three = Bundle::from_files(set(acv.name(), "default_steps = 3\ndefault_renewal = false")).unwrap();
    assert_eq!(
        three.default_config(),
        Config::ablation_steps(3).unwrap().without_renewal()
    );
    assert_eq!(three.default_name(), "3-steps-no-renewal");
    let last = "default_steps = 3\ndefault_renewal = false\ndefault_integration = false";
    let last = Bundle::from_files(set(acv.name(), last)).unwrap();
    let want = Config::ablation_steps(3)
        .unwrap()
        .without_renewal()
        .without_integration();
    assert_eq!(last.default_config(), want);
    assert!(!want.integrates() && three.default_config().integrates());
    assert_eq!(last.default_name(), "3-steps-no-renewal-no-integration");
    let alone = Bundle::from_files(set("igev-kitti15", "default_integration = false")).unwrap();
    assert_eq!(
        alone.default_config(),
        Preset::IgevKitti15.config().without_integration()
    );
    assert_eq!(alone.default_name(), "igev-kitti15-no-integration");

    for key in ["default_renewal", "default_integration"] {
        let e = Bundle::from_files(set(acv.name(), &format!("{key} = \"no\""))).expect_err("a string");
        assert!(matches!(&e, Error::Manifest(m) if m.contains(key)), "{key}: {e:?}");
    }
    for (preset, extra) in [("igev-kitti15", "default_steps = 3"), (acv.name(), "default_steps = 0")] {
        let e = Bundle::from_files(set(preset, extra)).expect_err(extra);
        assert!(
            matches!(&e, Error::Inconsistent(m) if m.contains("default_steps")),
            "{extra}: {e:?}"
        );
    }
}

/// A tar of the shipped bundle's files plus one raw entry (`name`, `kind`, `data`): the
/// header is written by hand, so names the tar crate itself refuses (`..`) can be made.
fn tar_with(name: &str, kind: tar::EntryType, data: &[u8], link: Option<&str>) -> Vec<u8> {
    let mut ar = tar::Builder::new(Vec::new());
    for (n, bytes) in files() {
        let mut h = tar::Header::new_gnu();
        h.set_size(bytes.len() as u64);
        h.set_mode(0o644);
        ar.append_data(&mut h, n, bytes.as_slice()).unwrap();
    }
    let mut h = tar::Header::new_gnu();
    h.as_old_mut().name[..name.len()].copy_from_slice(name.as_bytes());
    h.set_entry_type(kind);
    h.set_size(data.len() as u64);
    h.set_mode(0o644);
    if let Some(l) = link {
        h.as_old_mut().linkname[..l.len()].copy_from_slice(l.as_bytes());
    }
    h.set_cksum();
    ar.append(&h, data).unwrap();
    ar.into_inner().unwrap()
}

fn archive_error(bytes: &[u8]) -> String {
    match Bundle::from_bytes(bytes) {
        Err(Error::Archive(m)) => m,
        other => panic!("expected an archive error, got {other:?}"),
    }
}

#[test]
fn untrusted_archives_are_refused() {
    use tar::EntryType::{Link, Regular, Symlink};
    let good = tar_with("notes.txt", Regular, b"fine", None);
    assert!(Bundle::from_bytes(&good).is_ok(), "an extra plain file is harmless");
    for (name, kind, link, expect) in [
        ("../model.toml", Regular, None, "points outside"),
        ("/etc/model.toml", Regular, None, "points outside"),
        ("sub/../../x", Regular, None, "points outside"),
        ("model.toml", Regular, None, "appears twice"),
        ("evil", Symlink, Some("/etc/passwd"), "is a link"),
        ("hard", Link, Some("model.toml"), "is a link"),
    ] {
        let m = archive_error(&tar_with(name, kind, b"x", link));
        assert!(m.contains(expect), "{name}: {m}");
    }
    // A decompression bomb: 256 MB of zeros in a ~250 kB gzip stream, refused at the cap
    // (20 times its size plus 1 MB) instead of inflating it all.
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    let zeros = vec![0u8; 1 << 20];
    for _ in 0..256 {
        std::io::Write::write_all(&mut gz, &zeros).unwrap();
    }
    let bomb = gz.finish().unwrap();
    assert!(bomb.len() < 1 << 20, "{} bytes", bomb.len());
    let m = archive_error(&bomb);
    assert!(m.contains("decompression bomb"), "{m}");
    // The shipped bundle as a gzip archive inflates by far less than the cap.
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    std::io::Write::write_all(&mut gz, &good).unwrap();
    assert!(Bundle::from_bytes(&gz.finish().unwrap()).is_ok());
}

//! Every committed input (seeds and the regressions of past findings) runs through its target
//! without a panic, and every seed is accepted: the targets reach the parsers' whole
//! validation, not only their first check.

use std::path::Path;

#[test]
fn seeds_are_accepted_and_regressions_do_not_panic() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    for target in dv_fuzz::TARGETS {
        let seeds = dv_fuzz::files(&root.join("corpus").join(target));
        assert!(!seeds.is_empty(), "{target}: no seed corpus");
        for s in seeds {
            let data = std::fs::read(&s).unwrap();
            assert_eq!(
                dv_fuzz::run(target, &data),
                Ok(true),
                "{target}: seed {} refused",
                s.display()
            );
        }
        for r in dv_fuzz::files(&root.join("regressions").join(target)) {
            let data = std::fs::read(&r).unwrap();
            assert!(dv_fuzz::run(target, &data).is_ok(), "{}", r.display());
        }
    }
}

#[test]
fn broken_inputs_are_refused() {
    for target in dv_fuzz::TARGETS {
        for data in [&b""[..], b"\x00\x01garbage", &[0xff; 300]] {
            assert_eq!(dv_fuzz::run(target, data), Ok(false), "{target} accepted {data:?}");
        }
    }
}

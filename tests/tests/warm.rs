//! Video warm start through the shipped bundle (DESIGN §1.8): the rule's four outcomes, and a
//! warm frame is `run_warm` from the previous answer.

use dv_tests::{bundle_dir, root};
use dv_tract::warm::Start;
use dv_tract::{Bundle, Image, Limit, Options, Pipeline, WarmStart};

fn pair(i: usize) -> (usize, usize, Vec<u8>, Vec<u8>) {
    let d = root().join(format!("tests/data/synthetic/{i:04}"));
    let load = |n: &str| image::open(d.join(n)).expect("png").to_rgb8();
    let (l, r) = (load("left.png"), load("right.png"));
    (l.width() as usize, l.height() as usize, l.into_raw(), r.into_raw())
}

#[test]
fn warm_cold_scene_cut_and_unsure() {
    let bundle = Bundle::load(bundle_dir()).expect("bundle");
    let config = bundle.default_config();
    let mut p = Pipeline::new(bundle, Options::default()).expect("pipeline");
    let (w, h, l0, r0) = pair(0);
    let (li, ri) = (Image::new(w, h, &l0), Image::new(w, h, &r0));
    let mut rule = WarmStart::new();
    rule.min_sure = 0.0; // any answer is sure enough here: the test is about the rule's logic
    assert_eq!(rule.decide(&li).0, Start::Cold, "nothing to start from");
    let first = p.run(&li, &ri, &config, 0).expect("cold frame");
    assert!(rule.record(&li, &first));

    // The same view again: warm, from the previous answer.
    let (start, prior) = rule.decide(&li);
    assert_eq!(start, Start::Warm);
    let prior = prior.expect("a prior").to_vec();
    assert_eq!(prior, first.disparity);
    let warm = p
        .run_warm(&li, &ri, &config, 0, Limit::Full, &prior)
        .expect("warm frame");
    assert_eq!(warm.steps_done, config.steps);
    assert!(warm.timings.base.is_zero(), "no base pass on a warm frame");
    assert!(warm.disparity.iter().all(|d| d.is_finite() && *d >= 0.0));

    // Another scene: a cut, so cold.
    let (_, _, l1, _) = pair(1);
    assert_eq!(rule.decide(&Image::new(w, h, &l1)).0, Start::SceneCut);
    // Another size: cold.
    let small = vec![0u8; 32 * 32 * 3];
    assert_eq!(rule.decide(&Image::new(32, 32, &small)).0, Start::Cold);
    // An answer nobody is sure of is not kept: the next frame starts cold, as unsure.
    rule.min_sure = 1.01;
    assert!(!rule.record(&li, &first));
    assert_eq!(rule.decide(&li).0, Start::Unsure);
    rule.reset();
    assert_eq!(rule.decide(&li).0, Start::Cold);
    // A prior of the wrong size is refused with an error.
    assert!(p.run_warm(&li, &ri, &config, 0, Limit::Full, &prior[1..]).is_err());
}

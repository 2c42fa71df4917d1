//! dv-tract reproduces PyTorch on the shipped bundle (fixtures from `python -m models.fixtures`):
//! each graph within 1e-4 of its output range, the base disparity within 1e-3 px mean, and the
//! full DiffuVolume chain replayed with the recorded noise within 1e-2 px mean.

use dv_tests::{bundle_dir, fixtures_dir, mean_abs, read_npy, rel_to_range};
use dv_tract::dv_core::config::Preset;
use dv_tract::dv_core::volume::{build, Features};
use dv_tract::dv_core::Replay;
use dv_tract::{Bundle, Image, Options, Pipeline};

fn pair() -> (usize, usize, Vec<u8>, Vec<u8>) {
    let load = |n: &str| image::open(fixtures_dir().join(n)).expect("fixture png").to_rgb8();
    let (l, r) = (load("left.png"), load("right.png"));
    (l.width() as usize, l.height() as usize, l.into_raw(), r.into_raw())
}

#[test]
fn graphs_match_pytorch() {
    // The aggregators' last convolution in dv-core (the default), and left in tract.
    for layers_in_graph in [false, true] {
        println!("head in graph: {layers_in_graph}");
        graphs_match_pytorch_with(Options {
            layers_in_graph,
            ..Options::default()
        });
    }
}

fn graphs_match_pytorch_with(options: Options) {
    let bundle = Bundle::load(bundle_dir()).expect("bundle");
    let recipe = bundle.recipe();
    let mut p = Pipeline::new(bundle, options).expect("pipeline");
    let (w, h, _, _) = pair();
    // The encoder on PyTorch's own normalised inputs (isolates the graph from normalisation).
    let (_, left) = read_npy("left_normalised");
    let (shape, _) = read_npy("gwc_left");
    assert_eq!(shape[2] * 4, h);
    let (_, right_norm) = read_npy("right_normalised");
    let feats = p.encode(&left, &right_norm, w, h).expect("encoder");
    for (name, got) in ["gwc_left", "gwc_right", "cat_left", "cat_right"].iter().zip(&feats) {
        let (_, want) = read_npy(name);
        let e = rel_to_range(got, &want);
        println!("encoder {name}: max diff / range = {e:.2e}");
        assert!(e < 1e-4, "{name}: {e}");
    }
    // The volume dv-core builds from them equals PyTorch's build_volume.
    let (_, want_vol) = read_npy("volume");
    let f = Features {
        gwc_left: &feats[0],
        gwc_right: &feats[1],
        cat_left: &feats[2],
        cat_right: &feats[3],
        h: h / 4,
        w: w / 4,
    };
    let mut vol = vec![0.0f32; want_vol.len()];
    build(&recipe, &f, 48, &mut vol).expect("volume");
    let e = rel_to_range(&vol, &want_vol);
    println!("volume: max diff / range = {e:.2e}");
    assert!(e < 1e-4);
    // Both aggregator graphs on PyTorch's volume (and its probe filter).
    let (_, want) = read_npy("base_cost");
    let e = rel_to_range(&p.aggregate(&want_vol, None, w, h).expect("base graph"), &want);
    println!("base_aggregator: max diff / range = {e:.2e}");
    assert!(e < 1e-4);
    let (_, probe) = read_npy("filter_probe");
    let (_, want) = read_npy("aggregator_cost");
    let e = rel_to_range(
        &p.aggregate(&want_vol, Some(&probe), w, h).expect("aggregator graph"),
        &want,
    );
    println!("aggregator: max diff / range = {e:.2e}");
    assert!(e < 1e-4);
}

#[test]
fn base_and_full_chain_match_pytorch() {
    let bundle = Bundle::load(bundle_dir()).expect("bundle");
    let mut p = Pipeline::new(
        bundle,
        Options {
            keep_steps: true,
            ..Options::default()
        },
    )
    .expect("pipeline");
    let (w, h, l, r) = pair();
    let (li, ri) = (Image::new(w, h, &l), Image::new(w, h, &r));
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures_dir().join("fixtures.json")).expect("fixtures.json"))
            .expect("json");
    let draws = meta["noise_draws"].as_u64().expect("noise_draws") as usize;
    let mut noise = Vec::new();
    for i in 0..draws {
        noise.extend(read_npy(&format!("noise_{i:02}")).1);
    }
    let config = Preset::AcvnetSceneflow.config();
    let out = p
        .run_with_noise(&li, &ri, &config, &mut Replay::new(&noise))
        .expect("run");
    // The reference chain reads the f16-rounded volume, as the pipeline stores it.
    let (_, base) = read_npy("base_disparity");
    let out_base = out.base.as_deref().expect("the preset integrates the base");
    let eb = mean_abs(out_base, &base);
    println!("base disparity: mean |diff| = {eb:.2e} px");
    assert!(eb < 1e-3);
    // What the f16 storage itself costs against PyTorch's f32 volume (reported, loosely bounded).
    let (_, base32) = read_npy("base_disparity_f32_volume");
    let e16 = mean_abs(out_base, &base32);
    println!("base disparity against the f32-volume reference: mean |diff| = {e16:.2e} px");
    assert!(e16 < 1e-2);
    for (i, st) in out.steps.iter().enumerate() {
        let (_, want) = read_npy(&format!("step_{i:02}_disparity"));
        println!("step {i}: mean |diff| = {:.2e} px", mean_abs(&st.disparity, &want));
    }
    let (_, dv) = read_npy("dv_disparity");
    let ed = mean_abs(&out.disparity, &dv);
    println!("DiffuVolume disparity: mean |diff| = {ed:.2e} px");
    assert!(ed < 1e-2);
}

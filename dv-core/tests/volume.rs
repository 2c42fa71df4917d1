//! Cost-volume construction against a naive per-voxel reference (f32 exactly; f16 equal to
//! the reference rounded to f16).

use dv_core::volume::{build, build_channels, Features, Recipe};
use dv_core::Pcg32;
use half::f16;

fn random(n: usize, rng: &mut Pcg32) -> Vec<f32> {
    (0..n).map(|_| 2.0 * rng.uniform() - 1.0).collect()
}

fn naive(r: &Recipe, f: &Features<'_>, levels: usize) -> Vec<f32> {
    let (h, w) = (f.h, f.w);
    let cpg = r.gwc_features.checked_div(r.groups).unwrap_or(0);
    let mut out = vec![0.0; r.channels() * levels * h * w];
    for c in 0..r.channels() {
        for l in 0..levels {
            for y in 0..h {
                for x in 0..w {
                    if x < l {
                        continue;
                    }
                    let v = if c < r.groups {
                        let mut s = 0.0f32;
                        for k in 0..cpg {
                            let ch = c * cpg + k;
                            s += f.gwc_left[(ch * h + y) * w + x] * f.gwc_right[(ch * h + y) * w + x - l];
                        }
                        s / cpg as f32
                    } else if c < r.groups + r.cat_features {
                        f.cat_left[((c - r.groups) * h + y) * w + x]
                    } else {
                        f.cat_right[((c - r.groups - r.cat_features) * h + y) * w + x - l]
                    };
                    out[((c * levels + l) * h + y) * w + x] = v;
                }
            }
        }
    }
    out
}

#[test]
fn matches_naive_reference() {
    let mut rng = Pcg32::new(3);
    for (groups, gwc, cat, h, w, levels) in [
        (8, 32, 4, 3, 13, 12),
        (4, 8, 0, 2, 5, 8),
        (0, 0, 2, 2, 7, 6),
        (8, 32, 4, 1, 60, 48),
    ] {
        let r = Recipe {
            groups,
            gwc_features: gwc,
            cat_features: cat,
        };
        let (gl, gr) = (random(gwc * h * w, &mut rng), random(gwc * h * w, &mut rng));
        let (cl, cr) = (random(cat * h * w, &mut rng), random(cat * h * w, &mut rng));
        let f = Features {
            gwc_left: &gl,
            gwc_right: &gr,
            cat_left: &cl,
            cat_right: &cr,
            h,
            w,
        };
        let want = naive(&r, &f, levels);
        let mut got = vec![1.0f32; want.len()];
        build(&r, &f, levels, &mut got).unwrap();
        assert_eq!(got, want, "f32 volume, recipe {r:?}");
        let mut got16 = vec![f16::ONE; want.len()];
        build(&r, &f, levels, &mut got16).unwrap();
        for (a, b) in got16.iter().zip(&want) {
            assert_eq!(*a, f16::from_f32(*b));
        }
        // Any channel range (how dv-tract splits the build across threads) gives those
        // channels of the whole volume.
        let per = levels * h * w;
        for start in 0..r.channels() {
            for end in start..=r.channels() {
                let mut part = vec![1.0f32; (end - start) * per];
                build_channels(&r, &f, levels, start..end, &mut part).unwrap();
                assert_eq!(
                    part,
                    want[start * per..end * per],
                    "channels {start}..{end}, recipe {r:?}"
                );
            }
        }
        let mut one = vec![0.0f32; per];
        let c = r.channels();
        assert!(
            build_channels(&r, &f, levels, c..c + 1, &mut one).is_err(),
            "past the recipe"
        );
        assert!(
            build_channels(&r, &f, levels, 0..1, &mut one[1..]).is_err(),
            "wrong length"
        );
    }
}

#[test]
fn rejects_bad_shapes() {
    let z = vec![0.0f32; 32 * 6];
    let f = Features {
        gwc_left: &z,
        gwc_right: &z,
        cat_left: &z[..4 * 6],
        cat_right: &z[..4 * 6],
        h: 2,
        w: 3,
    };
    let r = Recipe {
        groups: 8,
        gwc_features: 32,
        cat_features: 4,
    };
    let mut out = vec![0.0f32; 16 * 4 * 6];
    assert!(build(&r, &f, 4, &mut out).is_ok());
    assert!(build(&r, &f, 5, &mut out).is_err(), "wrong output length");
    let bad = Recipe { groups: 5, ..r };
    assert!(
        build(&bad, &f, 4, &mut out).is_err(),
        "features not a multiple of groups"
    );
    let f2 = Features {
        gwc_left: &z[..10],
        ..f
    };
    assert!(build(&r, &f2, 4, &mut out).is_err(), "short feature map");
}

//! Invalid configurations and wrongly sized buffers return errors, never panic.

mod common;
use common::Toy;
use dv_core::config::{Config, Preset, Weights};
use dv_core::renewal::{Renewal, Value};
use dv_core::{
    filter, metrics, regress, renewal, twohot, Error, Grid, Map, Pcg32, Pixels, SampleError, Sampler, TimeBias,
    VolumeData, VolumeView, Workspace, T,
};

const L: usize = 48;

fn bias() -> Vec<[f32; L]> {
    vec![[0.0; L]; T]
}

#[test]
fn invalid_configurations() {
    let b = bias();
    let tb = TimeBias::new(&b).unwrap();
    let base = Preset::AcvnetSceneflow.config();
    let w = |v: &[f32]| Weights::from_slice(v).unwrap();
    let bad = [
        Config {
            steps: 0,
            ..base.clone()
        },
        Config {
            steps: 33,
            weights: Weights::new(),
            ..base.clone()
        },
        Config {
            weights: w(&[0.5, 0.5]),
            ..base.clone()
        },
        Config {
            weights: w(&[0.5, 0.0, 0.0, 0.0, 0.2, f32::NAN]),
            ..base.clone()
        },
        Config {
            weights: w(&[1.5, 0.0, 0.0, 0.0, -0.8, 0.3]),
            ..base.clone()
        },
        Config {
            weights: w(&[0.5, 0.0, 0.0, 0.0, 0.2, 0.2]),
            ..base.clone()
        },
        Config {
            eta: f64::NAN,
            ..base.clone()
        },
        Config {
            eta: -1.0,
            ..base.clone()
        },
        Config {
            eta: 5.0,
            ..base.clone()
        },
        Config {
            renewal: Some(Renewal {
                tau_base: f32::NAN,
                tau_unc: 3.0,
                value: Value::Uniform,
            }),
            ..base.clone()
        },
        Config {
            renewal: Some(Renewal {
                tau_base: 1.0,
                tau_unc: 0.0,
                value: Value::Uniform,
            }),
            ..base.clone()
        },
    ];
    for (i, c) in bad.into_iter().enumerate() {
        let e = Sampler::<L>::new(c, tb).unwrap_err();
        assert!(matches!(e, Error::InvalidConfig(_)), "config {i}: {e:?}");
        assert!(!e.to_string().is_empty());
    }
    for p in Preset::ALL {
        assert!(Sampler::<L>::new(p.config(), tb).is_ok(), "{p}");
        assert_eq!(p.name().parse::<Preset>().unwrap(), p);
    }
    assert!("acvnet".parse::<Preset>().is_err());
    for s in [1, 2, 4, 5, 10] {
        let c = Config::ablation_steps(s).unwrap();
        assert!(Sampler::<L>::new(c.clone(), tb).is_ok());
        assert!(Sampler::<L>::new(c.without_renewal().without_integration(), tb).is_ok());
    }
    assert!(Config::ablation_steps(0).is_err());
}

#[test]
fn bad_tables_and_grids() {
    let mut b = bias();
    b[500][3] = f32::INFINITY;
    assert_eq!(TimeBias::new(&b).unwrap_err(), Error::NonFinite("time bias table"));
    assert!(TimeBias::<L>::new(&b[..999]).is_err());
    assert!(TimeBias::<L>::from_flat(&[0.0; 48 * 1000 - 1]).is_err());
    assert!(TimeBias::<L>::from_flat(&[0.0; 48 * 1000]).is_ok());
    assert!(Grid::new(0, 4).is_err());
    assert!(Grid::from_image(30, 64).is_err());
    assert!(Grid::from_image(1 << 20, 64).is_err());
    assert!(Grid::from_image(32, 64).is_ok());
}

#[test]
fn wrongly_sized_buffers() {
    let grid = Grid::new(2, 3).unwrap();
    let (p, c) = (grid.pixels(), grid.cells());
    let mut out = vec![0.0; p];
    assert!(matches!(
        regress::regress::<L>(&vec![0.0; L * c - 1], grid, &mut out.clone(), &mut out),
        Err(Error::BufferSize { buffer: "cost", .. })
    ));
    assert!(regress::regress::<L>(&vec![0.0; L * c], grid, &mut vec![0.0; p + 1], &mut out).is_err());
    assert!(Map::all("d", &vec![0.0; p - 1], grid).is_err());
    assert!(Map::new("d", &vec![0.0; p], Pixels::Centres, grid).is_err());
    let full = Map::all("d", &out, grid).unwrap();
    assert!(twohot::reduce(full, grid, 192, &mut vec![0.0; c + 1]).is_err());
    assert!(twohot::encode(&vec![0.0; c], L, false, &mut vec![0.0; L * c + 1]).is_err());
    assert!(filter::compute::<L>(&vec![0.0; L * c], &[0.0; L], &mut vec![0.0; L * c - 1]).is_err());
    assert!(filter::compute::<L>(&vec![0.0; L * c + 1], &[0.0; L], &mut vec![0.0; L * c + 1]).is_err());
    let rn = Renewal {
        tau_base: 1.0,
        tau_unc: 1.0,
        value: Value::Uniform,
    };
    assert!(renewal::update_reliable(full, full, full, grid, &rn, &mut vec![0.0; c + 1]).is_err());
    assert!(renewal::apply(&mut vec![0.0; L * c], &vec![0.0; L * c], &[0.0; 0]).is_err());
    assert!(metrics::evaluate(&out, &vec![0.0; p + 3], 192.0).is_err());
    assert!(VolumeView::new(VolumeData::F32(&[0.0; 10]), 1, L, 2, 3).is_err());
    let config = Preset::AcvnetSceneflow.config();
    let mut small = vec![0.0; Workspace::<L>::len(grid, &config) - 1];
    assert!(Workspace::<L>::new(grid, &config, &mut small).is_err());
}

#[test]
fn sampler_rejects_mismatched_volume_and_propagates_aggregator_failures() {
    let b = bias();
    let config = Preset::AcvnetSceneflow.config();
    let sampler = Sampler::<L>::new(config.clone(), TimeBias::new(&b).unwrap()).unwrap();
    let grid = Grid::new(2, 3).unwrap();
    let mut slab = vec![0.0; Workspace::<L>::len(grid, &config)];
    let mut ws = Workspace::<L>::new(grid, &config, &mut slab).unwrap();
    let data = vec![0.0f32; L * 3 * 3];
    let wrong = VolumeView::new(VolumeData::F32(&data), 1, L, 3, 3).unwrap();
    let mut toy = Toy::new(vec![3.0; 9]);
    let e = sampler.run(&wrong, &mut toy, &mut Pcg32::new(0), &mut ws).unwrap_err();
    assert!(matches!(e, SampleError::Core(Error::Dimensions(_))));

    struct Failing;
    impl dv_core::Aggregator for Failing {
        type Error = &'static str;
        fn base(&mut self, _: &VolumeView<'_>, _: &mut [f32]) -> Result<(), Self::Error> {
            Err("graph failed")
        }
        fn filtered(&mut self, _: &VolumeView<'_>, _: &[f32], _: &mut [f32]) -> Result<(), Self::Error> {
            Err("graph failed")
        }
    }
    let good_data = vec![0.0f32; L * grid.cells()];
    let good = VolumeView::new(VolumeData::F32(&good_data), 1, L, 2, 3).unwrap();
    assert_eq!(
        sampler.run(&good, &mut Failing, &mut Pcg32::new(0), &mut ws),
        Err(SampleError::Aggregator("graph failed"))
    );

    struct Nan;
    impl dv_core::Aggregator for Nan {
        type Error = &'static str;
        fn base(&mut self, _: &VolumeView<'_>, c: &mut [f32]) -> Result<(), Self::Error> {
            c.fill(f32::NAN);
            Ok(())
        }
        fn filtered(&mut self, _: &VolumeView<'_>, _: &[f32], c: &mut [f32]) -> Result<(), Self::Error> {
            c.fill(0.0);
            Ok(())
        }
    }
    assert_eq!(
        sampler.run(&good, &mut Nan, &mut Pcg32::new(0), &mut ws),
        Err(SampleError::Core(Error::NonFinite("base cost")))
    );
}

#[test]
fn metrics_follow_design_section_6() {
    let gt = [10.0, 100.0, 0.0, 200.0, f32::INFINITY, 50.0];
    let pred = [10.5, 103.5, 7.0, 7.0, 7.0, 52.5];
    let m = metrics::evaluate(&pred, &gt, 192.0).unwrap();
    assert_eq!(m.count, 3); // gt 0, ≥ maxdisp and inf are skipped
    assert!((m.epe - (0.5 + 3.5 + 2.5) / 3.0).abs() < 1e-9);
    assert!((m.bad1 - 2.0 / 3.0).abs() < 1e-9);
    assert!((m.bad3 - 1.0 / 3.0).abs() < 1e-9);
    assert!((m.d1 - 0.0).abs() < 1e-9, "3.5 px is not > 5 % of 100");
    let nan_pred = [f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0];
    assert!(metrics::evaluate(&nan_pred, &gt, 192.0).is_err());
    let mut mean = metrics::Mean::default();
    mean.add(&m);
    mean.add(&metrics::Metrics {
        epe: 1.0,
        count: 5,
        ..Default::default()
    });
    assert_eq!(mean.images(), 2);
    assert!((mean.mean().epe - (m.epe + 1.0) / 2.0).abs() < 1e-12);
}

//! One bundle graph: parsed once (ONNX or NNEF), then planned per padded size and precision.
//!
//! Spatial axes are bound per frame size: ONNX graphs get concrete input facts when a size is
//! first seen. NNEF graphs are stored per padded size (`model.toml` `sizes`): tract 0.23 types
//! our graphs with symbolic sizes, but cannot serialise a transposed convolution whose output
//! size is a symbolic floor division (`2·(3+4·R)/4`), so each NNEF graph is fixed to one size.

use crate::bundle::{Bundle, GraphSpec};
use crate::error::{graph_err, Error, Result};
use crate::peel::{drop_unused_inputs, Feed, Peel, PeeledConvs, PeeledHead, PeeledInput, PeeledTop};
use crate::precision::{sized_file, Precision, NNEF_EXT};
use crate::run::Plan;
use std::collections::HashMap;
use std::fmt;
use tract_nnef::prelude::*;
use tract_nnef::tract_core::model::Graph as Graph_;

enum Source {
    #[cfg(feature = "onnx")]
    Onnx(tract_onnx::prelude::InferenceModel),
    /// Typed graphs by padded `(width, height)`.
    Nnef(HashMap<(usize, usize), TypedModel>),
}

/// A planned graph: tract's plan and the layers taken out of it for `dv-core`.
pub(crate) struct Planned {
    /// The plan.
    pub(crate) plan: Plan,
    /// The trailing one-channel convolution, when peeled.
    pub(crate) head: Option<PeeledHead>,
    /// What feeds each plan input, in order (the graph's inputs, less those whose every use
    /// was peeled, then the peeled layers' outputs).
    pub(crate) feeds: Vec<Feed>,
    /// The top between the plan's output and the head, when peeled (then `head` is too).
    pub(crate) top: Option<PeeledTop>,
    /// The trailing 2-D convolutions, when peeled (the whole reference encoder).
    pub(crate) convs: Option<PeeledConvs>,
}

/// Keeps tract off its Intel AMX int8 matrix kernel (`avx512amx_mmm_i32_16x16`) on CPUs that
/// have AMX: in tract-linalg 0.23.10 it faults now and then on a `tileloaddt1` of the packed
/// right-hand operand (`dv-tract`'s `tests/head.rs`, int8 plan next to an f32 one: SIGSEGV in
/// about 1 run in 40 on this project's Sapphire Rapids build machine, gdb backtrace in the
/// tract kernel). Without it tract uses its AVX-512 VNNI int8 kernels, exact integer sums as
/// well, so the same results. Set as a process-wide tract config value, below the
/// environment: `TRACT_CPU_ISA` set by the user wins. It takes effect only if no tract kernel
/// was chosen in this process before (tract probes the instruction set once). x86-64 only:
/// tract panics on a feature token of another architecture.
fn avoid_amx_int8() {
    #[cfg(target_arch = "x86_64")]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            // Fails only when another config already set a different value: that one is kept.
            let _ = tract_nnef::tract_core::knobs::set_config_global("TRACT_CPU_ISA", "-amx-int8");
        });
    }
}

/// Runs tract's reader of `file` (`read`), its panics an error ([`crate::error::catch_panic`]:
/// `tests/fuzz/regressions/graph/` holds a graph tract-onnx 0.23.10 panics on).
fn reader<T>(file: &str, read: impl FnOnce() -> T) -> Result<T> {
    crate::error::catch_panic(read).ok_or_else(|| Error::Interface {
        file: file.into(),
        message: "tract's reader failed on it (a malformed graph)".into(),
    })
}

/// A parsed graph with its interface checked against `model.toml`.
pub(crate) struct Graph {
    pub(crate) file: String,
    source: Source,
}

/// How a graph's inputs scale with the padded size: `(channels, levels, divisor)` per input,
/// where the spatial axes are `rows / divisor` and `cols / divisor`; `levels == 0` for 4-D.
pub(crate) type InputShapes = [(usize, usize, usize)];

#[cfg(feature = "onnx")]
fn input_dims(shapes: &InputShapes, rows: TDim, cols: TDim, multiple: usize) -> Vec<Vec<TDim>> {
    shapes
        .iter()
        .map(|&(c, l, div)| {
            let k = (multiple / div) as i64;
            let mut d = vec![1.to_dim(), c.to_dim()];
            if l > 0 {
                d.push(l.to_dim());
            }
            d.push(rows.clone() * k);
            d.push(cols.clone() * k);
            d
        })
        .collect()
}

fn names<F, O>(model: &Graph_<F, O>, outlets: &[OutletId], labels: bool) -> Vec<String>
where
    F: Fact + Clone + 'static,
    O: fmt::Debug + fmt::Display + AsRef<dyn Op> + AsMut<dyn Op> + Clone + 'static,
{
    outlets
        .iter()
        .map(|o| {
            labels
                .then(|| model.outlet_label(*o).map(str::to_string))
                .flatten()
                .unwrap_or_else(|| model.node(o.node).name.clone())
        })
        .collect()
}

fn check_names(file: &str, what: &str, got: Vec<String>, want: &[String]) -> Result<()> {
    if got != want {
        return Err(Error::Interface {
            file: file.into(),
            message: format!("{what} are {got:?}, model.toml says {want:?}"),
        });
    }
    Ok(())
}

impl Graph {
    /// Parses `file` (the spec's file, or its int8 variant; for NNEF bundles, one file per
    /// size in `sizes`) and checks its input/output names.
    pub(crate) fn parse(bundle: &Bundle, spec: &GraphSpec, file: &str) -> Result<Graph> {
        avoid_amx_int8();
        let sizes = &bundle.manifest().sizes;
        let source = if file.ends_with(NNEF_EXT) {
            if sizes.is_empty() {
                return Err(Error::Manifest(format!(
                    "`{file}` is NNEF but model.toml lists no `sizes`"
                )));
            }
            let mut by_size = HashMap::new();
            for &[w, h] in sizes {
                let f = sized_file(file, w, h);
                let err = |e| graph_err(&f, e);
                let bytes = bundle.file(&f)?;
                let model = reader(&f, || {
                    tract_nnef::nnef().model_for_read(&mut std::io::Cursor::new(bytes))
                })?
                .map_err(err)?;
                check_names(
                    &f,
                    "inputs",
                    names(&model, model.input_outlets().map_err(err)?, false),
                    &spec.inputs,
                )?;
                check_names(
                    &f,
                    "outputs",
                    names(&model, model.output_outlets().map_err(err)?, true),
                    &spec.outputs,
                )?;
                by_size.insert((w, h), model);
            }
            Source::Nnef(by_size)
        } else {
            Self::parse_onnx(file, bundle.file(file)?, spec)?
        };
        Ok(Graph {
            file: file.to_string(),
            source,
        })
    }

    #[cfg(feature = "onnx")]
    fn parse_onnx(file: &str, bytes: &[u8], spec: &GraphSpec) -> Result<Source> {
        use tract_onnx::prelude::Framework as _;
        let err = |e| graph_err(file, e);
        let model = reader(file, || {
            tract_onnx::onnx()
                .with_ignore_output_shapes(true)
                .with_ignore_value_info(true)
                .model_for_read(&mut std::io::Cursor::new(bytes))
        })?
        .map_err(err)?;
        check_names(
            file,
            "inputs",
            names(&model, model.input_outlets().map_err(err)?, false),
            &spec.inputs,
        )?;
        check_names(
            file,
            "outputs",
            names(&model, model.output_outlets().map_err(err)?, true),
            &spec.outputs,
        )?;
        Ok(Source::Onnx(model))
    }

    #[cfg(not(feature = "onnx"))]
    fn parse_onnx(file: &str, _bytes: &[u8], _spec: &GraphSpec) -> Result<Source> {
        Err(Error::Interface {
            file: file.into(),
            message: "this build reads NNEF bundles only (convert with `dv model convert`)".into(),
        })
    }

    /// Plans the graph for a padded `rows × cols` frame; with `peel`, the layers
    /// [`PeeledHead::peel`], [`PeeledInput::peel`], [`PeeledTop::peel`] and
    /// [`PeeledConvs::peel`] recognise are returned for `dv-core` to run instead.
    pub(crate) fn plan(
        &self,
        shapes: &InputShapes,
        (rows, cols): (usize, usize),
        multiple: usize,
        precision: Precision,
        peel: bool,
    ) -> Result<Planned> {
        let err = |e| graph_err(&self.file, e);
        #[cfg(not(feature = "onnx"))]
        let _ = (shapes, multiple); // only ONNX graphs are typed per size here
        let typed = match &self.source {
            #[cfg(feature = "onnx")]
            Source::Onnx(_) => self.typed_onnx(shapes, (rows, cols), multiple)?,
            Source::Nnef(by_size) => match by_size.get(&(cols, rows)) {
                Some(m) => m.clone(),
                None => {
                    let mut have: Vec<String> = by_size.keys().map(|(w, h)| format!("{w}x{h}")).collect();
                    have.sort();
                    return Err(Error::Input(format!(
                        "this NNEF bundle has graphs for padded sizes {} only, not {cols}x{rows} \
                         (convert one with `dv model convert --size {cols}x{rows}`)",
                        have.join(", ")
                    )));
                }
            },
        };
        let mut typed = if precision == Precision::F16 {
            let filter = tract_nnef::tract_core::transform::NodeFilter {
                include: None,
                exclude: Some(vec!["/head".into()]),
            };
            tract_nnef::tract_core::transform::build_float_translator(f32::datum_type(), f16::datum_type(), filter)
                .transform_into(typed)
                .map_err(err)?
        } else {
            typed
        };
        let head = if peel { PeeledHead::peel(&mut typed, ()) } else { None };
        if let Some(h) = &head {
            h.head()
                .map_err(|e| graph_err(&self.file, format!("its last convolution: {e}")))?;
        }
        let mut feeds = if peel {
            PeeledInput::peel_inputs(&mut typed).map_err(err)?
        } else {
            Feed::inputs(&typed)
        };
        let top = if head.is_some() {
            PeeledTop::peel(&mut typed, &feeds)
        } else {
            None
        };
        let convs = if peel { PeeledConvs::peel(&mut typed, ()) } else { None };
        drop_unused_inputs(&mut typed, &mut feeds).map_err(err)?;
        for feed in &feeds {
            if let Feed::Layer(p) = feed {
                p.check()
                    .map_err(|e| graph_err(&self.file, format!("a convolution of its volume: {e}")))?;
            }
        }
        let plan = typed.into_optimized().and_then(runnable).map_err(err)?;
        Ok(Planned {
            plan,
            head,
            feeds,
            top,
            convs,
        })
    }

    /// The ONNX graph typed for a padded `rows × cols` frame.
    #[cfg(feature = "onnx")]
    fn typed_onnx(&self, shapes: &InputShapes, (rows, cols): (usize, usize), multiple: usize) -> Result<TypedModel> {
        use tract_onnx::prelude::InferenceModelExt as _;
        let err = |e| graph_err(&self.file, e);
        let Source::Onnx(m) = &self.source else {
            return Err(Error::Input(format!("`{}` is already NNEF", self.file)));
        };
        let mut m = m.clone();
        let dims = input_dims(shapes, (rows / multiple).to_dim(), (cols / multiple).to_dim(), multiple);
        for (i, d) in dims.into_iter().enumerate() {
            m.set_input_fact(i, f32::fact(d).into()).map_err(err)?;
        }
        m.into_typed().map_err(err)
    }

    /// The graph as NNEF (`.nnef.tgz`, deterministic bytes) for one padded `rows × cols` size.
    #[cfg(feature = "onnx")]
    pub(crate) fn to_nnef(&self, shapes: &InputShapes, size: (usize, usize), multiple: usize) -> Result<Vec<u8>> {
        let err = |e| graph_err(&self.file, e);
        let typed = self
            .typed_onnx(shapes, size, multiple)?
            .into_decluttered()
            .map_err(err)?;
        let gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
        let gz = tract_nnef::nnef()
            .write_to_tar_with_config(&typed, gz, false, true)
            .map_err(err)?;
        gz.finish().map_err(|e| graph_err(&self.file, e))
    }
}

/// The plan of an optimised model in whichever of tract's two evaluation orders keeps fewer
/// tensor bytes alive at once. tract's default order minimises the number of live tensors, not
/// their bytes: on the reference aggregator at 640×480 it packs the 59 MB input of the 1×1
/// skip conv while the 63 MB padded copy for the strided conv is alive, and keeps the packed
/// copy until the graph's end; the plain topological order peaks 32 MB lower (`memprofile`).
fn runnable(model: TypedModel) -> TractResult<Plan> {
    use tract_nnef::tract_core::{plan::SimplePlan, runtime::RunOptions};
    let model = Arc::new(model);
    let tensors = SimplePlan::new_with_options(model.clone(), &RunOptions::default())?;
    let plain = RunOptions {
        skip_order_opt_ram: true,
        ..RunOptions::default()
    };
    let topological = SimplePlan::new_with_options(model, &plain)?;
    Ok(if live_bytes_peak(&topological) < live_bytes_peak(&tensors) {
        topological
    } else {
        tensors
    })
}

/// The most bytes of node outputs alive at once when `plan` runs, in the order it runs them:
/// an output lives from its node's step to its last consumer's (the graph's outputs to the
/// end). Packed matrix operands count their packed size. Views allocate nothing and keep their
/// input alive as long as themselves: a lazy im2col (its fact reports the im2col matrix's
/// size, which is never built) and a reshape (`IntoShape`) that is its input's last consumer
/// (it takes the input's buffer over; otherwise it copies). Outputs of unknown size count 0.
fn live_bytes_peak(plan: &Plan) -> usize {
    use tract_nnef::tract_core::internal::DimLike as _;
    use tract_nnef::tract_core::ops::{change_axes::IntoShape, matmul::pack::OptMatMulPack};
    let model = plan.model();
    let order = plan.order_without_consts();
    let mut last = vec![None; model.nodes().len()];
    for (i, &n) in order.iter().enumerate() {
        last[n] = Some(i);
        for input in &model.node(n).inputs {
            last[input.node] = last[input.node].max(Some(i));
        }
    }
    for o in model.output_outlets().into_iter().flatten() {
        last[o.node] = Some(order.len());
    }
    let mut view_of = vec![None; model.nodes().len()];
    for (i, &n) in order.iter().enumerate() {
        let node = model.node(n);
        if let [input] = node.inputs[..] {
            let reshape = node.op_is::<IntoShape>() && last[input.node] == Some(i);
            if reshape || node.op().name() == "LazyIm2col" {
                view_of[n] = Some(input.node);
            }
        }
    }
    // A view keeps its input alive: extend lifetimes, latest views first, so chains carry over.
    for &n in order.iter().rev() {
        if let Some(input) = view_of[n] {
            last[input] = last[input].max(last[n]);
        }
    }
    let bytes = |n: usize| -> usize {
        let node = model.node(n);
        if view_of[n].is_some() {
            return 0;
        }
        let packed = node.op_is::<OptMatMulPack>();
        node.outputs
            .iter()
            .filter_map(|o| {
                let f = &o.fact;
                let size = if packed {
                    f.mem_size()
                } else {
                    f.shape.volume() * f.datum_type.size_of()
                };
                size.to_usize().ok()
            })
            .sum()
    };
    let mut frees = vec![Vec::new(); order.len() + 1];
    for &n in order {
        if let Some(l) = last[n] {
            frees[l].push(n);
        }
    }
    let (mut alive, mut peak) = (0usize, 0usize);
    for (i, &n) in order.iter().enumerate() {
        alive += bytes(n);
        peak = peak.max(alive);
        alive -= frees[i].iter().map(|&m| bytes(m)).sum::<usize>();
    }
    peak
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::peel::*;
    use crate::pipeline::input_shapes;

    /// The shipped bundle in `models/<dir>`.
    fn shipped(dir: &str) -> Bundle {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../models")
            .join(dir);
        Bundle::load(path).expect("bundle")
    }

    /// The shipped aggregators planned at a padded 320×128 (a size the NNEF bundle holds).
    fn planned(dir: &str, peel: bool) -> Vec<Planned> {
        let bundle = shipped(dir);
        let m = bundle.manifest().clone();
        let [_, vol, filt] = input_shapes(m.channels);
        [
            (&m.graphs.base_aggregator, &[vol][..]),
            (&m.graphs.aggregator, &[vol, filt][..]),
        ]
        .into_iter()
        .map(|(spec, shapes)| {
            let g = Graph::parse(&bundle, spec, &spec.file).expect("graph");
            let p = g
                .plan(shapes, (128, 320), m.pad_multiple, Precision::F32, peel)
                .expect("plan");
            assert_eq!(p.plan.model().inputs.len(), p.feeds.len(), "{}", spec.file);
            p
        })
        .collect()
    }

    #[test]
    fn peeled_plans_take_no_volume_and_end_before_the_phase_convs_onnx_and_nnef() {
        for dir in ["bundle", "bundle-nnef"] {
            for (p, filtered) in planned(dir, true).into_iter().zip([false, true]) {
                // Only the strided convs' outputs feed the plan; the skip conv runs in the top.
                let [Feed::Layer(down), Feed::Layer(down2)] = &p.feeds[..] else {
                    panic!("{dir}: {} feeds", p.feeds.len())
                };
                // `down2` and `mid2` come from the first chain's output, which the plan
                // still reads (`up2`'s residual add), so it stays plan input 0.
                assert_eq!(
                    (down.source, down2.source, down2.layer, down2.filtered),
                    (None, Some(0), FirstLayer::Down, false),
                    "{dir}"
                );
                assert_eq!(down2.shape, [1, 32, 12, 8, 20], "{dir}");
                let relus: Vec<bool> = down2.then.iter().map(|s| s.relu).collect();
                assert_eq!(
                    (down2.relu, &relus[..], down2.then[0].bias.len()),
                    (true, &[true][..], 32)
                );
                assert_eq!(
                    (down.layer, down.filtered, down.bias.len()),
                    (FirstLayer::Down, filtered, 16)
                );
                assert_eq!(down.shape, [1, 16, 24, 16, 40], "{dir}");
                // The stride-1 conv behind it (its ReLU's only use) comes with it, ReLUs fused.
                let relus: Vec<bool> = down.then.iter().map(|s| s.relu).collect();
                assert_eq!((down.relu, &relus[..]), (true, &[true][..]), "{dir}");
                assert_eq!(down.then[0].bias.len(), 16, "{dir}");
                let tail = p.top.as_ref().expect("top peeled");
                assert_eq!((tail.skip.layer, tail.skip.filtered), (FirstLayer::Pointwise, filtered));
                assert_eq!(tail.phases, [1, 64, 24, 16, 40], "{dir}");
                // `mid3` and `up1`'s phase conv come off too: the plan ends at their input
                // (`up2`'s `relu(add)`), in ONNX (an explicit pad) and NNEF (the conv's own).
                let pc = tail.phase_convs.as_ref().expect("phase convs peeled");
                assert_eq!(
                    (pc.input.as_slice(), pc.mid.bias.len(), pc.bias.len()),
                    (&[1, 16, 24, 16, 40][..], 16, 64)
                );
                assert_eq!(
                    p.plan.model().output_fact(0).unwrap().shape.as_concrete(),
                    Some(&pc.input[..])
                );
                assert!(p.head.is_some());
            }
            let kept = planned(dir, false);
            assert!(matches!(kept[0].feeds[..], [Feed::Input(0)]), "{dir}");
            assert!(matches!(kept[1].feeds[..], [Feed::Input(0), Feed::Input(1)]), "{dir}");
            assert!(kept.iter().all(|p| p.head.is_none() && p.top.is_none()));
        }
    }

    #[test]
    fn encoders_are_peeled_whole_onnx_and_nnef() {
        for dir in ["bundle", "bundle-nnef"] {
            let bundle = shipped(dir);
            let m = bundle.manifest().clone();
            let [img, _, _] = input_shapes(m.channels);
            let spec = &m.graphs.encoder;
            let g = Graph::parse(&bundle, spec, &spec.file).expect("graph");
            let p = g
                .plan(&[img, img], (128, 320), m.pad_multiple, Precision::F32, true)
                .expect("plan");
            let convs = p.convs.expect("the encoder peeled");
            // Per image: the two stride-2 stem convs, two residual blocks (two 3×3 each) and
            // the two 1×1 heads.
            let forms: Vec<(usize, usize)> = convs.steps.iter().map(|s| (s.k, s.stride)).collect();
            let count = |f: (usize, usize)| forms.iter().filter(|&&g| g == f).count();
            assert_eq!(
                (count((3, 2)), count((3, 1)), count((1, 1))),
                (4, 8, 4),
                "{dir}: {forms:?}"
            );
            let residual_relus = convs.steps.iter().filter(|s| s.residual.is_some() && s.relu).count();
            assert_eq!(residual_relus, 4, "{dir}");
            // Nothing is left in the plan: its outputs are the two images.
            assert_eq!(convs.plan_dims, [[3, 128, 320]; 2], "{dir}");
            assert_eq!(p.plan.model().outputs, p.plan.model().inputs, "{dir}");
            assert!(convs.outputs.iter().all(|v| matches!(v, Value::Step(_))));
            let kept = g
                .plan(&[img, img], (128, 320), m.pad_multiple, Precision::F32, false)
                .expect("plan");
            assert!(kept.convs.is_none() && kept.plan.model().outputs.len() == 4);
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn graphs_keep_tract_off_amx_int8() {
        use tract_linalg::isa::{native, Isa};
        use tract_nnef::tract_core::knobs::set_config_global;
        planned("bundle", true);
        // The knob is installed on every x86-64 CPU, AMX or not: a config that asks for the
        // AMX kernel now conflicts with it, and the same value is accepted again.
        assert!(set_config_global("TRACT_CPU_ISA", "+amx-int8").is_err());
        assert!(set_config_global("TRACT_CPU_ISA", "-amx-int8").is_ok());
        assert!(!native().has(Isa::X86_64AmxInt8), "{:?}", native());
    }
}

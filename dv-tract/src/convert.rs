//! ONNX → NNEF conversion of a whole bundle: the drone build of `dv-tract` (no `onnx` feature)
//! reads NNEF only, which also loads faster (no protobuf, graphs already typed).

use crate::bundle::{hex, Bundle};
use crate::error::{Error, Result};
use crate::graph::Graph;
use crate::pipeline::{input_shapes, padded, MAX_SIDE, MIN_SIDE};
use crate::precision::{int8_file, sized_file, NNEF_EXT};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;

/// `encoder.onnx` → `encoder.nnef.tgz` (NNEF names are kept).
fn nnef_name(file: &str) -> String {
    let stem = file
        .strip_suffix(NNEF_EXT)
        .or_else(|| file.strip_suffix(".onnx"))
        .unwrap_or(file);
    format!("{stem}{NNEF_EXT}")
}

/// Converts every graph of an ONNX `bundle` to NNEF for each frame size in `sizes` (`(width,
/// height)`, padded to the bundle's multiple), rewrites `model.toml` (file names, `sizes`,
/// SHA-256s) and validates the result. The int8 variants are converted when tract
/// can serialise them; the ones it cannot (tract 0.23 has no NNEF form for the ONNX
/// `QuantizeLinear` it imports) are left out and named in the returned notes.
pub fn to_nnef(bundle: &Bundle, sizes: &[(usize, usize)]) -> Result<(Bundle, Vec<String>)> {
    let m = bundle.manifest();
    if !m.sizes.is_empty() {
        return Err(Error::Input(
            "the bundle is NNEF already; convert its ONNX original".into(),
        ));
    }
    let mult = m.pad_multiple;
    let side_ok = |v: usize| (MIN_SIDE..=MAX_SIDE).contains(&v);
    if sizes.is_empty() || sizes.iter().any(|&(w, h)| !side_ok(w) || !side_ok(h)) {
        return Err(Error::Input(format!(
            "NNEF conversion needs one or more sizes of {MIN_SIDE} to {MAX_SIDE} pixels a side"
        )));
    }
    let mut padded: Vec<(usize, usize)> = sizes.iter().map(|&(w, h)| (padded(w, mult), padded(h, mult))).collect();
    padded.sort();
    padded.dedup();
    let manifest_err = |s: &str| Error::Manifest(s.to_string());
    let text = std::str::from_utf8(bundle.file("model.toml")?).map_err(|_| manifest_err("not UTF-8"))?;
    let mut table: toml::Table = toml::from_str(text).map_err(|e| Error::Manifest(e.message().to_string()))?;
    let [img, vol, filt] = input_shapes(m.channels);
    let graphs = [
        ("encoder", &m.graphs.encoder, vec![img, img]),
        ("base_aggregator", &m.graphs.base_aggregator, vec![vol]),
        ("aggregator", &m.graphs.aggregator, vec![vol, filt]),
    ];
    let mut files = BTreeMap::new();
    let mut sums = toml::Table::new();
    let mut notes = Vec::new();
    for (key, spec, shapes) in graphs {
        for (src, optional) in [(spec.file.clone(), false), (int8_file(&spec.file), true)] {
            if optional && bundle.file(&src).is_err() {
                continue;
            }
            let converted = Graph::parse(bundle, spec, &src).and_then(|g| {
                padded
                    .iter()
                    .map(|&(w, h)| Ok((sized_file(&nnef_name(&src), w, h), g.to_nnef(&shapes, (h, w), mult)?)))
                    .collect::<Result<Vec<_>>>()
            });
            let graphs = match converted {
                Ok(g) => g,
                Err(e) if optional => {
                    notes.push(format!("left out {src}: {e}"));
                    continue;
                }
                Err(e) => return Err(e),
            };
            for (name, bytes) in graphs {
                sums.insert(name.clone(), hex(&Sha256::digest(&bytes)).into());
                files.insert(name, bytes);
            }
        }
        let entry = table
            .get_mut("graphs")
            .and_then(|g| g.get_mut(key))
            .and_then(|g| g.as_table_mut())
            .ok_or_else(|| manifest_err("no [graphs] tables"))?;
        entry.insert("file".into(), nnef_name(&spec.file).into());
    }
    let bias = &m.time_bias.file;
    files.insert(bias.clone(), bundle.file(bias)?.to_vec());
    sums.insert(bias.clone(), hex(&Sha256::digest(bundle.file(bias)?)).into());
    table.insert("sha256".into(), sums.into());
    let sizes: Vec<toml::Value> = padded.iter().map(|&(w, h)| vec![w as i64, h as i64].into()).collect();
    table.insert("sizes".into(), sizes.into());
    files.insert("model.toml".into(), table.to_string().into_bytes());
    Ok((Bundle::from_files(files)?, notes))
}

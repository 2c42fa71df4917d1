//! Model bundles (DESIGN §4): a folder, a tar(.gz) archive of it, or the same bytes in memory.
//! Everything is validated before use: format, files, checksums, sizes, the bias table.

use crate::error::{Error, Result};
use crate::precision::{int8_file, Precision};
use dv_core::config::{Config, Preset};
use dv_core::volume::Recipe;
use serde::Deserialize;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

/// The disparity levels this runtime is compiled for (`L`, a `dv-core` const generic).
pub const LEVELS: usize = 48;

/// The largest bundle file accepted (graphs of a Pi-class model are a few MB).
const MAX_FILE_BYTES: u64 = 512 << 20;

/// How many times its size a gzip bundle may inflate to (its graphs compress ~1.1–3×).
const MAX_INFLATION: u64 = 20;

/// Input normalisation: RGB, `x/255`, then `(x − mean)/std`.
#[derive(Debug, Clone, Deserialize)]
pub struct Normalisation {
    /// Per-channel mean.
    pub mean: [f32; 3],
    /// Per-channel standard deviation.
    pub std: [f32; 3],
}

/// The volume recipe (features form).
#[derive(Debug, Clone, Deserialize)]
pub struct VolumeSpec {
    /// `features` (the only form this runtime builds itself).
    pub form: String,
    /// Group-wise correlation groups.
    pub groups: usize,
    /// Correlation features per view.
    pub gwc_features: usize,
    /// Concatenation features per view.
    pub cat_features: usize,
}

/// One graph: its file and its input/output names.
#[derive(Debug, Clone, Deserialize)]
pub struct GraphSpec {
    /// File name inside the bundle.
    pub file: String,
    /// Input names, in order.
    pub inputs: Vec<String>,
    /// Output names, in order.
    pub outputs: Vec<String>,
}

/// The three graphs of a bundle.
#[derive(Debug, Clone, Deserialize)]
pub struct Graphs {
    /// Features-form encoder.
    pub encoder: GraphSpec,
    /// The frozen base network's aggregation.
    pub base_aggregator: GraphSpec,
    /// The DiffuVolume aggregation (takes `volume` and `filter`).
    pub aggregator: GraphSpec,
}

impl Graphs {
    /// The three, in the order encoder, base aggregator, aggregator.
    pub fn all(&self) -> [&GraphSpec; 3] {
        [&self.encoder, &self.base_aggregator, &self.aggregator]
    }
}

/// Where `b(t)` lives.
#[derive(Debug, Clone, Deserialize)]
pub struct TimeBiasSpec {
    /// File name inside the bundle.
    pub file: String,
    /// `[T, L]`.
    pub shape: [usize; 2],
}

/// `model.toml`.
#[derive(Debug, Clone, Deserialize)]
pub struct Manifest {
    /// Bundle format version (1).
    pub format: i64,
    /// Model name.
    pub name: String,
    /// Maximum disparity (pixels, exclusive).
    pub maxdisp: usize,
    /// Image-to-volume downsampling (4).
    pub downsample: usize,
    /// Disparity levels `L`.
    pub levels: usize,
    /// Volume channels `C`.
    pub channels: usize,
    /// Diffusion steps `T`.
    pub timesteps: usize,
    /// Input sides must be a multiple of this (the runtime pads).
    pub pad_multiple: usize,
    /// The sampler preset chosen on validation data.
    pub default_preset: String,
    /// Whether the default runs the preset's volume renewal (optional, default `true`): a
    /// bundle whose network does better without it on validation data says `false`, and the
    /// default is then the preset without renewal (`dv --no-renewal`).
    #[serde(default = "on")]
    pub default_renewal: bool,
    /// Whether the default integrates the base and earlier steps into its output (optional,
    /// default `true`); `false` makes the default the last step's disparity alone
    /// (`dv --no-integration`).
    #[serde(default = "on")]
    pub default_integration: bool,
    /// Optional: the default is the paper's step ablation of the `acvnet-sceneflow` schedule
    /// with this many steps (`dv --steps`; 1 to 32; only with that preset).
    #[serde(default)]
    pub default_steps: Option<usize>,
    /// Training iterations of the shipped weights (informational).
    #[serde(default)]
    pub trained_iterations: u64,
    /// Padded `[width, height]`s an NNEF bundle's graphs are fixed to (one graph file per size,
    /// see [`crate::precision::sized_file`]); empty for ONNX bundles, which plan any size.
    #[serde(default)]
    pub sizes: Vec<[usize; 2]>,
    /// Input normalisation.
    pub normalisation: Normalisation,
    /// Volume recipe.
    pub volume: VolumeSpec,
    /// Graph files.
    pub graphs: Graphs,
    /// Bias table.
    pub time_bias: TimeBiasSpec,
    /// SHA-256 of every file, by name.
    pub sha256: BTreeMap<String, String>,
}

/// A validated bundle held in memory.
#[derive(Debug, Clone)]
pub struct Bundle {
    manifest: Manifest,
    files: BTreeMap<String, Vec<u8>>,
    time_bias: Vec<[f32; LEVELS]>,
    preset: Preset,
    default: Config,
}

/// The SHA-256 of `data` in lower-case hex, as `model.toml`'s `sha256` table writes it.
pub fn sha256_hex(data: &[u8]) -> String {
    hex(&Sha256::digest(data))
}

pub(crate) fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn on() -> bool {
    true
}

/// The name `dv` gives the step ablation of the `acvnet-sceneflow` schedule (`dv --steps N`).
pub fn steps_name(steps: usize) -> String {
    format!("{steps}-steps")
}

/// `name` with the suffixes `dv` adds for what its ablation flags turned off: `-no-renewal`,
/// then `-no-integration`. [`Bundle::default_name`] and `dv`'s flags name alike through it.
pub fn ablated_name(name: &str, renewal_off: bool, integration_off: bool) -> String {
    let mut n = name.to_string();
    if renewal_off {
        n += "-no-renewal";
    }
    if integration_off {
        n += "-no-integration";
    }
    n
}

/// A `model.toml` parse error with the line it is on, so a wrong value names its key.
fn manifest_error(text: &str, e: &toml::de::Error) -> Error {
    let Some(span) = e.span() else {
        return Error::Manifest(e.message().to_string());
    };
    // `get`: a span off a char boundary must not panic (it counts as line 1 then).
    let line = text.get(..span.start).unwrap_or("").matches('\n').count() + 1;
    let src = text.lines().nth(line - 1).unwrap_or("").trim();
    Error::Manifest(format!("line {line} (`{src}`): {}", e.message()))
}

/// A parser's message as one short printable line: it may quote the bytes it choked on.
fn printable(e: &dyn std::fmt::Display) -> String {
    let safe = |c: char| {
        if c.is_control() || c == char::REPLACEMENT_CHARACTER {
            '?'
        } else {
            c
        }
    };
    e.to_string().chars().map(safe).take(160).collect()
}

impl Bundle {
    /// Loads a bundle folder, or a `.tar` / `.tar.gz` / `.tgz` archive of one.
    pub fn load(path: impl AsRef<Path>) -> Result<Bundle> {
        let path = path.as_ref();
        let io = |source| Error::Io {
            path: path.to_path_buf(),
            source,
        };
        let meta = std::fs::metadata(path).map_err(io)?;
        if meta.is_dir() {
            let mut files = BTreeMap::new();
            for entry in std::fs::read_dir(path).map_err(io)? {
                let entry = entry.map_err(io)?;
                let p = entry.path();
                if !p.is_file() {
                    continue;
                }
                let Some(name) = p.file_name().and_then(|n| n.to_str()) else {
                    continue;
                };
                let len = entry.metadata().map_err(io)?.len();
                if len > MAX_FILE_BYTES {
                    return Err(Error::Archive(format!(
                        "`{name}` is {len} bytes, larger than any bundle file"
                    )));
                }
                let data = std::fs::read(&p).map_err(|source| Error::Io {
                    path: p.clone(),
                    source,
                })?;
                files.insert(name.to_string(), data);
            }
            Bundle::from_files(files)
        } else {
            let bytes = std::fs::read(path).map_err(io)?;
            Bundle::from_bytes(&bytes)
        }
    }

    /// Loads a bundle from the bytes of a tar archive (gzip-compressed or not).
    pub fn from_bytes(bytes: &[u8]) -> Result<Bundle> {
        let mut plain = Vec::new();
        let data: &[u8] = if bytes.starts_with(&[0x1f, 0x8b]) {
            // A bundle's graphs compress by a few times at most: a stream that inflates far
            // beyond that is a decompression bomb, refused once it passes the cap (so at most
            // the cap is ever allocated).
            let cap = (MAX_INFLATION * bytes.len() as u64 + (1 << 20)).min(4 * MAX_FILE_BYTES);
            flate2::read::GzDecoder::new(bytes)
                .take(cap + 1)
                .read_to_end(&mut plain)
                .map_err(|e| Error::Archive(format!("bad gzip stream: {e}")))?;
            if plain.len() as u64 > cap {
                return Err(Error::Archive(format!(
                    "the archive inflates past {MAX_INFLATION} times its size: refused as a decompression bomb"
                )));
            }
            &plain
        } else {
            bytes
        };
        // Every tar header the tar crate (and GNU / POSIX tar) writes carries this magic; without
        // it the bytes are no archive at all, and the parser's errors would quote them.
        if data.get(257..262) != Some(b"ustar".as_slice()) {
            return Err(Error::Archive(
                "not a bundle: neither a folder nor a .tar / .tar.gz archive of one (a bundle holds model.toml and its graphs)"
                    .into(),
            ));
        }
        let mut files = BTreeMap::new();
        let mut ar = tar::Archive::new(data);
        let entries = ar
            .entries()
            .map_err(|e| Error::Archive(format!("not a tar archive: {}", printable(&e))))?;
        for entry in entries {
            let mut entry = entry.map_err(|e| Error::Archive(format!("corrupt tar entry: {}", printable(&e))))?;
            let path = entry
                .path()
                .map_err(|e| Error::Archive(format!("bad entry name: {}", printable(&e))))?
                .into_owned();
            let shown = printable(&path.display());
            // Archives are untrusted: nothing that could point outside the bundle passes.
            if path.is_absolute() || path.components().any(|c| matches!(c, std::path::Component::ParentDir)) {
                return Err(Error::Archive(format!("entry `{shown}` points outside the bundle")));
            }
            let kind = entry.header().entry_type();
            if kind.is_symlink() || kind.is_hard_link() {
                return Err(Error::Archive(format!(
                    "entry `{shown}` is a link: bundles hold files only"
                )));
            }
            if !kind.is_file() {
                continue; // folders
            }
            // Bundles are flat; an archive of the folder puts files under one directory.
            let Some(name) = path.file_name().and_then(|n| n.to_str()).map(str::to_string) else {
                continue;
            };
            if files.contains_key(&name) {
                return Err(Error::Archive(format!("`{name}` appears twice in the archive")));
            }
            if entry.size() > MAX_FILE_BYTES {
                return Err(Error::Archive(format!("`{name}` is too large for a bundle file")));
            }
            let mut data = Vec::new();
            entry
                .read_to_end(&mut data)
                .map_err(|e| Error::Archive(format!("cannot read `{name}`: {}", printable(&e))))?;
            files.insert(name, data);
        }
        if files.is_empty() {
            return Err(Error::Archive("archive holds no files".into()));
        }
        Bundle::from_files(files)
    }

    /// Validates a bundle given as named files (`model.toml` and what it names).
    pub fn from_files(files: BTreeMap<String, Vec<u8>>) -> Result<Bundle> {
        let toml_bytes = files
            .get("model.toml")
            .ok_or_else(|| Error::MissingFile("model.toml".into()))?;
        let text = std::str::from_utf8(toml_bytes).map_err(|_| Error::Manifest("not UTF-8".into()))?;
        // Check the format first, so a future bundle says so instead of "missing field".
        let raw: toml::Table = toml::from_str(text).map_err(|e| manifest_error(text, &e))?;
        match raw.get("format").and_then(|v| v.as_integer()) {
            Some(1) => {}
            Some(f) => return Err(Error::UnsupportedFormat(f)),
            None => return Err(Error::Manifest("missing integer `format`".into())),
        }
        let manifest: Manifest = toml::from_str(text).map_err(|e| manifest_error(text, &e))?;
        Self::check_sizes(&manifest)?;
        let preset: Preset = manifest
            .default_preset
            .parse()
            .map_err(|_| Error::Inconsistent(format!("unknown default_preset `{}`", manifest.default_preset)))?;
        let mut default = match manifest.default_steps {
            None => preset.config(),
            Some(s) if preset == Preset::AcvnetSceneflow => Config::ablation_steps(s)
                .map_err(|_| Error::Inconsistent(format!("default_steps = {s}: use 1 to 32")))?,
            Some(_) => {
                return Err(Error::Inconsistent(format!(
                    "default_steps applies to the acvnet-sceneflow schedule only, not `{}`",
                    manifest.default_preset
                )))
            }
        };
        if !manifest.default_renewal {
            default = default.without_renewal();
        }
        if !manifest.default_integration {
            default = default.without_integration();
        }
        let mut named = vec![manifest.time_bias.file.clone()];
        for spec in manifest.graphs.all() {
            if manifest.sizes.is_empty() {
                named.push(spec.file.clone());
            }
            for &[w, h] in &manifest.sizes {
                named.push(crate::precision::sized_file(&spec.file, w, h));
            }
        }
        for file in &named {
            if !files.contains_key(file.as_str()) {
                return Err(Error::MissingFile(file.clone()));
            }
            if !manifest.sha256.contains_key(file.as_str()) {
                return Err(Error::Manifest(format!("no sha256 for `{file}`")));
            }
        }
        // Every file with a checksum is checked, optional ones (int8 variants) included.
        for (file, expected) in &manifest.sha256 {
            let Some(data) = files.get(file.as_str()) else {
                continue;
            };
            let actual = hex(&Sha256::digest(data));
            if !actual.eq_ignore_ascii_case(expected) {
                return Err(Error::Checksum {
                    file: file.clone(),
                    expected: expected.clone(),
                    actual,
                });
            }
        }
        let time_bias = Self::read_bias(&manifest, &files[manifest.time_bias.file.as_str()])?;
        Ok(Bundle {
            manifest,
            files,
            time_bias,
            preset,
            default,
        })
    }

    fn check_sizes(m: &Manifest) -> Result<()> {
        let bad = |s: String| Err(Error::Inconsistent(s));
        if m.levels != LEVELS {
            return bad(format!("levels = {}, this runtime is built for {LEVELS}", m.levels));
        }
        if m.downsample != dv_core::DOWNSAMPLE || m.maxdisp != m.levels * m.downsample {
            return bad(format!(
                "maxdisp {} must equal levels {} x downsample {} (= 4)",
                m.maxdisp, m.levels, m.downsample
            ));
        }
        if m.timesteps != dv_core::T || m.time_bias.shape != [dv_core::T, LEVELS] {
            return bad(format!(
                "time bias shape {:?} / timesteps {} must be [{}, {LEVELS}]",
                m.time_bias.shape,
                m.timesteps,
                dv_core::T
            ));
        }
        if m.volume.form != "features" {
            return bad(format!(
                "volume form `{}` is not supported (only `features`)",
                m.volume.form
            ));
        }
        let recipe = Recipe {
            groups: m.volume.groups,
            gwc_features: m.volume.gwc_features,
            cat_features: m.volume.cat_features,
        };
        if recipe.channels() != m.channels {
            return bad(format!(
                "channels = {} but the recipe gives groups + 2 x cat_features = {}",
                m.channels,
                recipe.channels()
            ));
        }
        if m.volume.groups != 0 && !m.volume.gwc_features.is_multiple_of(m.volume.groups) {
            return bad("gwc_features is not a multiple of groups".into());
        }
        if m.pad_multiple == 0 || !m.pad_multiple.is_multiple_of(dv_core::DOWNSAMPLE) || m.pad_multiple > 256 {
            return bad(format!(
                "pad_multiple {} must be a multiple of 4 up to 256",
                m.pad_multiple
            ));
        }
        if m.normalisation.std.iter().any(|s| !(s.is_finite() && *s > 0.0))
            || m.normalisation.mean.iter().any(|v| !v.is_finite())
        {
            return bad("normalisation mean/std must be finite, std > 0".into());
        }
        let g = &m.graphs;
        let io = |s: &GraphSpec, i: &[&str], o: usize| {
            s.inputs.iter().map(String::as_str).eq(i.iter().copied()) && s.outputs.len() == o
        };
        if !io(&g.encoder, &["left", "right"], 4) {
            return bad("encoder must take [left, right] and give 4 feature maps".into());
        }
        if !io(&g.base_aggregator, &["volume"], 1) || !io(&g.aggregator, &["volume", "filter"], 1) {
            return bad("aggregators must take [volume] / [volume, filter] and give one cost".into());
        }
        Ok(())
    }

    fn read_bias(m: &Manifest, data: &[u8]) -> Result<Vec<[f32; LEVELS]>> {
        let file = m.time_bias.file.clone();
        let want = dv_core::T * LEVELS * 4;
        if data.len() != want {
            return Err(Error::TimeBias {
                file,
                message: format!("{} bytes, {want} expected (f32 [1000][48])", data.len()),
            });
        }
        let mut rows = vec![[0.0f32; LEVELS]; dv_core::T];
        for (i, c) in data.chunks_exact(4).enumerate() {
            let v = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            if !v.is_finite() {
                return Err(Error::TimeBias {
                    file,
                    message: format!("non-finite value at t = {}, bin {}", i / LEVELS, i % LEVELS),
                });
            }
            rows[i / LEVELS][i % LEVELS] = v;
        }
        Ok(rows)
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The bundle's default sampler preset.
    pub fn default_preset(&self) -> Preset {
        self.preset
    }

    /// The bundle's default sampler configuration: [`Bundle::default_preset`]'s, or with
    /// `default_steps` the step ablation of its schedule ([`Config::ablation_steps`]), without
    /// renewal when `default_renewal` is `false`, without dense integration when
    /// `default_integration` is `false`.
    pub fn default_config(&self) -> Config {
        self.default.clone()
    }

    /// The name of [`Bundle::default_config`], as `dv` names the same options: the preset's
    /// (or `N-steps`), with `-no-renewal` when renewal is off and `-no-integration` when
    /// integration is.
    pub fn default_name(&self) -> String {
        let m = &self.manifest;
        let name = m
            .default_steps
            .map_or_else(|| self.preset.name().to_string(), steps_name);
        ablated_name(&name, !m.default_renewal, !m.default_integration)
    }

    /// `b(t)` rows for all `T`.
    pub fn time_bias(&self) -> &[[f32; LEVELS]] {
        &self.time_bias
    }

    /// The volume recipe.
    pub fn recipe(&self) -> Recipe {
        Recipe {
            groups: self.manifest.volume.groups,
            gwc_features: self.manifest.volume.gwc_features,
            cat_features: self.manifest.volume.cat_features,
        }
    }

    /// Every file by name (`model.toml` included).
    pub fn files(&self) -> &BTreeMap<String, Vec<u8>> {
        &self.files
    }

    /// The bundle as one gzip-compressed tar archive (flat; loads with [`Bundle::from_bytes`]).
    pub fn to_archive(&self) -> Result<Vec<u8>> {
        let io = |e: std::io::Error| Error::Archive(format!("cannot write archive: {e}"));
        let gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
        let mut ar = tar::Builder::new(gz);
        for (name, data) in &self.files {
            let mut header = tar::Header::new_gnu();
            header.set_size(data.len() as u64);
            header.set_mode(0o644);
            header.set_mtime(315_532_800); // fixed: the same bundle gives the same bytes
            header.set_cksum();
            ar.append_data(&mut header, name, data.as_slice()).map_err(io)?;
        }
        ar.into_inner().map_err(io)?.finish().map_err(io)
    }

    /// The file a graph runs from at `precision`: for [`Precision::Int8`] its int8 variant
    /// ([`int8_file`]) when the bundle has one, else `file` itself.
    pub fn graph_file(&self, file: &str, precision: Precision) -> String {
        let int8 = int8_file(file);
        if precision == Precision::Int8 && self.files.contains_key(&int8) {
            int8
        } else {
            file.to_string()
        }
    }

    /// The manifest's graph files (encoder, base aggregator, aggregator) that have an int8
    /// variant in the bundle.
    pub fn int8_graphs(&self) -> Vec<&str> {
        self.manifest
            .graphs
            .all()
            .into_iter()
            .map(|spec| spec.file.as_str())
            .filter(|f| self.files.contains_key(&int8_file(f)))
            .collect()
    }

    /// The bytes of a bundle file (checksummed).
    pub fn file(&self, name: &str) -> Result<&[u8]> {
        self.files
            .get(name)
            .map(Vec::as_slice)
            .ok_or_else(|| Error::MissingFile(name.into()))
    }
}

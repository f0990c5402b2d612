//! The native MLP path: the shipped policy's weights read once from `policy.pt`, run by
//! [`lumos_kernels`] with no libtorch call and no allocation per step.
//!
//! # Where the weights come from
//!
//! `train_ppo.py` exports a **frozen** trace (`torch.jit.freeze(torch.jit.trace(...))`).
//! Freezing folds the parameters into constants, so the module has no
//! `named_parameters` left; the weights live in the TorchScript archive itself:
//!
//! * `<root>/data.pkl` — names the top-level class, e.g. `__torch__.___torch_mangle_12
//!   DeterministicActor`;
//! * `<root>/code/__torch__/<module>.py` — its `forward` in TorchScript source, for this
//!   export a straight line of `torch.flatten`, `torch.linear(x, CONSTANTS.c0,
//!   CONSTANTS.c1)`, `torch.relu` / `torch.tanh`, `return`;
//! * `<root>/constants.pkl` — a pickled tuple of `torch._utils._rebuild_tensor_v2`
//!   records (storage key, offset, size, stride) and `<root>/constants/<key>`, the raw
//!   little-endian `float32` storages.
//!
//! [`NativeMlp::from_torchscript`] reads exactly these (through the `zip` crate that tch
//! already depends on, and a small pickle reader for the few opcodes such records use),
//! so every `models/<task>/policy.pt` shipped so far and every future export of the same
//! script works with no sidecar file. Anything that is not a chain of `linear` layers with
//! optional `relu`/`tanh` after each (a `conv`, a `layer_norm`, a `sigmoid`, an unfrozen
//! module calling `self.<submodule>`, a branch) is refused with
//! [`NativeLoadError::UnsupportedArchitecture`] naming the file, the line and the call found;
//! such models still run through [`crate::Policy`].
//!
//! # The check at load
//!
//! [`NativePolicy::load`] loads the tch [`crate::Policy`] from the same directory (which
//! validates `obs_norm.json` and `metadata.json` exactly as before), reads the MLP, and then
//! runs 64 probe observations through both paths. A difference above 1e-4 refuses the
//! model ([`NativeLoadError::Mismatch`]): a native path that silently disagrees with the
//! model it claims to run is worse than none. The tests hold the shipped policies to 1e-5.
//!
//! # Acting
//!
//! [`NativePolicy::act`] and [`NativePolicy::act_batch`] apply the convention of
//! `models/README.md` with the same code as [`crate::Policy`] (normalisation in `f64`,
//! rounded to `f32`; clipping by comparison, NaN stays NaN). They take `&mut self` because
//! the hidden activations live in buffers allocated at load; clone the policy for each
//! acting thread (the weights are copied, a few hundred KB).

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use lumos_kernels::{Activation, Isa, Linear, ShapeError};

use crate::{Policy, PolicyError, PolicyLoadError, POLICY_FILE};

/// Largest difference between native and tch actions on the load-time probes.
pub const LOAD_CHECK_TOL: f32 = 1e-4;
/// Number of probe observations of the load-time check.
pub const LOAD_CHECK_PROBES: usize = 64;

/// Why the native path could not be built for a policy. One line, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum NativeLoadError {
    /// The policy directory itself does not load (see [`PolicyLoadError`]).
    #[error(transparent)]
    Policy(#[from] PolicyLoadError),
    /// `policy.pt` is not a readable TorchScript zip archive, or an entry is missing.
    #[error("cannot read TorchScript archive {}: {reason}", path.display())]
    Archive {
        /// The `policy.pt` file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The module is not a stack of `linear` layers with `relu`/`tanh` activations.
    #[error(
        "unsupported policy architecture in {}: {found}; the native path runs only a chain of \
         torch.linear with optional torch.relu/torch.tanh (a frozen export of train_ppo.py), \
         use Policy (tch) for this model",
        path.display()
    )]
    UnsupportedArchitecture {
        /// The `policy.pt` file.
        path: PathBuf,
        /// What was found, with the archive entry and line.
        found: String,
    },
    /// `constants.pkl` or a storage is malformed, of another dtype, or of the wrong size.
    #[error("bad weights in {}: {reason}", path.display())]
    BadConstants {
        /// The `policy.pt` file.
        path: PathBuf,
        /// What is wrong, naming the constant.
        reason: String,
    },
    /// The native forward disagrees with tch's on the load-time probe observations.
    #[error(
        "native forward of {} disagrees with tch: max |native - tch| = {max_abs_diff:e} > {tol:e} \
         over {probes} probe observations",
        path.display()
    )]
    Mismatch {
        /// The `policy.pt` file.
        path: PathBuf,
        /// Largest absolute difference of the actions.
        max_abs_diff: f32,
        /// The tolerance, [`LOAD_CHECK_TOL`].
        tol: f32,
        /// Number of probes.
        probes: usize,
    },
}

/// One layer: `y = activation(W x + b)`.
#[derive(Clone, Debug)]
pub struct NativeLayer {
    /// Weights and bias (zero when the export had `bias=False`).
    pub linear: Linear,
    /// The activation that follows (`Identity` if none).
    pub activation: Activation,
}

/// A chain of [`NativeLayer`]s read from a TorchScript archive.
#[derive(Clone, Debug)]
pub struct NativeMlp {
    layers: Vec<NativeLayer>,
}

impl NativeMlp {
    /// Reads the layers of a frozen TorchScript MLP (see the module docs for the format).
    pub fn from_torchscript(path: &Path) -> Result<NativeMlp, NativeLoadError> {
        read_torchscript_mlp(path)
    }

    /// The layers, input first.
    pub fn layers(&self) -> &[NativeLayer] {
        &self.layers
    }

    /// Input dimension.
    pub fn in_dim(&self) -> usize {
        self.layers[0].linear.cols()
    }

    /// Output dimension.
    pub fn out_dim(&self) -> usize {
        self.layers[self.layers.len() - 1].linear.rows()
    }

    /// E.g. `17 -> 256 relu -> 256 relu -> 6`.
    pub fn describe(&self) -> String {
        let mut s = self.in_dim().to_string();
        for l in &self.layers {
            s += &format!(" -> {}", l.linear.rows());
            match l.activation {
                Activation::Identity => {}
                Activation::Relu => s += " relu",
                Activation::Tanh => s += " tanh",
            }
        }
        s
    }

    /// The same MLP run by `isa` (tests and benchmarks force the portable path with it).
    pub fn with_isa(self, isa: Isa) -> Result<NativeMlp, ShapeError> {
        let layers = self
            .layers
            .into_iter()
            .map(|l| {
                Ok(NativeLayer {
                    linear: l.linear.with_isa(isa)?,
                    activation: l.activation,
                })
            })
            .collect::<Result<_, ShapeError>>()?;
        Ok(NativeMlp { layers })
    }

    fn widest(&self) -> usize {
        self.layers
            .iter()
            .map(|l| l.linear.rows().max(l.linear.cols()))
            .max()
            .unwrap_or(0)
    }
}

/// A source policy on the native path: normalisation, [`NativeMlp`], clipping, scratch
/// buffers. Built from a [`Policy`]; its actions equal tch's to float32 rounding.
#[derive(Clone, Debug)]
pub struct NativePolicy {
    dir: PathBuf,
    mlp: NativeMlp,
    mean: Vec<f64>,
    std: Vec<f64>,
    clip_obs: f64,
    action_low: Vec<f32>,
    action_high: Vec<f32>,
    /// Normalised observation, then the two ping-pong hidden buffers.
    x: Vec<f32>,
    h0: Vec<f32>,
    h1: Vec<f32>,
}

impl Policy {
    /// The native path for this policy: reads the weights from its `policy.pt` and checks
    /// them against this module on probe observations ([`NativePolicy::from_policy`]).
    pub fn native(&self) -> Result<NativePolicy, NativeLoadError> {
        NativePolicy::from_policy(self)
    }
}

impl NativePolicy {
    /// Loads `dir` as [`Policy::load`] does, reads the MLP from `dir/policy.pt` and checks
    /// the native forward against tch's.
    pub fn load(dir: &Path) -> Result<NativePolicy, NativeLoadError> {
        NativePolicy::from_policy(&Policy::load(dir)?)
    }

    /// The native path of an already loaded [`Policy`].
    pub fn from_policy(policy: &Policy) -> Result<NativePolicy, NativeLoadError> {
        let mlp = NativeMlp::from_torchscript(&policy.dir.join(POLICY_FILE))?;
        NativePolicy::with_mlp(policy, mlp)
    }

    /// `policy`'s statistics and bounds with the given MLP, which must have the policy's
    /// dimensions and agree with its tch module on the probes.
    pub fn with_mlp(policy: &Policy, mlp: NativeMlp) -> Result<NativePolicy, NativeLoadError> {
        let path = policy.dir.join(POLICY_FILE);
        let unsupported = |found: String| NativeLoadError::UnsupportedArchitecture {
            path: path.clone(),
            found,
        };
        if mlp.in_dim() != policy.obs_dim() || mlp.out_dim() != policy.act_dim() {
            return Err(unsupported(format!(
                "MLP {} does not map obs_dim {} to act_dim {}",
                mlp.describe(),
                policy.obs_dim(),
                policy.act_dim()
            )));
        }
        let w = mlp.widest();
        let mut native = NativePolicy {
            dir: policy.dir.clone(),
            mean: policy.mean.clone(),
            std: policy.std.clone(),
            clip_obs: policy.clip_obs,
            action_low: policy.action_low.clone(),
            action_high: policy.action_high.clone(),
            x: vec![0.0; policy.obs_dim()],
            h0: vec![0.0; w],
            h1: vec![0.0; w],
            mlp,
        };
        let (d, a, n) = (policy.obs_dim(), policy.act_dim(), LOAD_CHECK_PROBES);
        let obs = probe_observations(&native.mean, &native.std, n);
        let mut want = vec![0f32; n * a];
        policy
            .act_batch(&obs, n, &mut want)
            .map_err(|e| NativeLoadError::Archive {
                path: path.clone(),
                reason: format!("tch forward of the load-time probes failed: {e}"),
            })?;
        let mut got = vec![0f32; n * a];
        native
            .act_batch(&obs, n, &mut got)
            .expect("probe buffers have the policy's dimensions");
        debug_assert_eq!(obs.len(), n * d);
        let max_abs_diff = got
            .iter()
            .zip(&want)
            .map(|(g, w)| if g == w { 0.0 } else { (g - w).abs() })
            .fold(
                0f32,
                |m, v| if v.is_nan() { f32::INFINITY } else { m.max(v) },
            );
        if max_abs_diff > LOAD_CHECK_TOL {
            return Err(NativeLoadError::Mismatch {
                path,
                max_abs_diff,
                tol: LOAD_CHECK_TOL,
                probes: n,
            });
        }
        Ok(native)
    }

    /// The same policy run by kernel implementation `isa`.
    pub fn with_isa(mut self, isa: Isa) -> Result<NativePolicy, ShapeError> {
        self.mlp = self.mlp.with_isa(isa)?;
        Ok(self)
    }

    /// The kernel implementation in use.
    pub fn isa(&self) -> Isa {
        self.mlp.layers[0].linear.isa()
    }

    /// The MLP.
    pub fn mlp(&self) -> &NativeMlp {
        &self.mlp
    }

    /// The policy directory this was loaded from.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Observation dimension.
    pub fn obs_dim(&self) -> usize {
        self.mean.len()
    }

    /// Action dimension.
    pub fn act_dim(&self) -> usize {
        self.action_low.len()
    }

    /// Lower action bounds.
    pub fn action_low(&self) -> &[f32] {
        &self.action_low
    }

    /// Upper action bounds.
    pub fn action_high(&self) -> &[f32] {
        &self.action_high
    }

    /// Acts on one raw observation (`obs_dim` values) into `out` (`act_dim` values):
    /// normalise, MLP, clip. No allocation.
    pub fn act(&mut self, obs: &[f32], out: &mut [f32]) -> Result<(), PolicyError> {
        self.check(obs, 1, out)?;
        self.forward_one(obs, out);
        crate::clip_actions(out, &self.action_low, &self.action_high);
        Ok(())
    }

    /// Acts on `n` row-major observations into `n` row-major actions, one row at a time
    /// (the weights stay in cache). `n == 0` is a no-op. No allocation.
    pub fn act_batch(&mut self, obs: &[f32], n: usize, out: &mut [f32]) -> Result<(), PolicyError> {
        self.check(obs, n, out)?;
        let (d, a) = (self.obs_dim(), self.act_dim());
        for (o, y) in obs.chunks_exact(d).zip(out.chunks_exact_mut(a)) {
            self.forward_one(o, y);
        }
        crate::clip_actions(out, &self.action_low, &self.action_high);
        Ok(())
    }

    fn check(&self, obs: &[f32], n: usize, out: &[f32]) -> Result<(), PolicyError> {
        let (d, a) = (self.obs_dim(), self.act_dim());
        if obs.len() != n * d {
            return Err(PolicyError::ObsLength {
                expected: n * d,
                got: obs.len(),
                n,
                obs_dim: d,
            });
        }
        if out.len() != n * a {
            return Err(PolicyError::OutLength {
                expected: n * a,
                got: out.len(),
                n,
                act_dim: a,
            });
        }
        Ok(())
    }

    /// Lengths checked by the caller; every layer's dimensions were checked at load.
    fn forward_one(&mut self, obs: &[f32], out: &mut [f32]) {
        crate::normalise_rows(obs, &mut self.x, &self.mean, &self.std, self.clip_obs);
        let layers = &self.mlp.layers;
        let last = layers.len() - 1;
        let (mut src, mut dst) = (&mut self.h0, &mut self.h1);
        let ok = if last == 0 {
            layers[0]
                .linear
                .apply_act(&self.x, out, layers[0].activation)
        } else {
            let l0 = &layers[0];
            let mut r = l0
                .linear
                .apply_act(&self.x, &mut src[..l0.linear.rows()], l0.activation);
            for l in &layers[1..last] {
                r = r.and_then(|_| {
                    l.linear.apply_act(
                        &src[..l.linear.cols()],
                        &mut dst[..l.linear.rows()],
                        l.activation,
                    )
                });
                std::mem::swap(&mut src, &mut dst);
            }
            let l = &layers[last];
            r.and_then(|_| {
                l.linear
                    .apply_act(&src[..l.linear.cols()], out, l.activation)
            })
        };
        debug_assert!(ok.is_ok(), "{ok:?}");
    }
}

/// Deterministic observations around the statistics: normalised values spread over
/// about [-3, 3], with every tenth a large one that the clip at `clip_obs` catches.
fn probe_observations(mean: &[f64], std: &[f64], n: usize) -> Vec<f32> {
    let d = mean.len();
    let mut s = 0x2545_F491_4F6C_DD1Du64;
    let mut out = Vec::with_capacity(n * d);
    for k in 0..n {
        for j in 0..d {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            let u = (s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0;
            let z = if k % 10 == 9 { 30.0 * u } else { 3.0 * u };
            out.push((mean[j] + z * std[j]) as f32);
        }
    }
    out
}

// ---------------------------------------------------------------------------------------
// Reading the TorchScript archive
// ---------------------------------------------------------------------------------------

/// Upper bounds on what is read from the archive (a corrupt size field must not make us
/// allocate gigabytes).
const MAX_TEXT_BYTES: u64 = 1 << 20;
const MAX_STORAGE_BYTES: u64 = 1 << 30;

struct Archive {
    path: PathBuf,
    zip: zip::ZipArchive<File>,
    root: String,
}

impl Archive {
    fn open(path: &Path) -> Result<Archive, NativeLoadError> {
        let bad = |reason: String| NativeLoadError::Archive {
            path: path.to_path_buf(),
            reason,
        };
        let file = File::open(path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => NativeLoadError::Policy(PolicyLoadError::MissingFile {
                path: path.to_path_buf(),
            }),
            _ => NativeLoadError::Policy(PolicyLoadError::Io {
                path: path.to_path_buf(),
                source: e,
            }),
        })?;
        let zip =
            zip::ZipArchive::new(file).map_err(|e| bad(format!("not a zip archive ({e})")))?;
        // The archive's single top directory: `policy/` for train_ppo.py exports.
        let root = zip
            .file_names()
            .find_map(|n| n.strip_suffix("/data.pkl").filter(|r| !r.contains('/')))
            .map(str::to_string)
            .ok_or_else(|| bad("no <root>/data.pkl entry: not a TorchScript module".into()))?;
        Ok(Archive {
            path: path.to_path_buf(),
            zip,
            root,
        })
    }

    fn has(&self, name: &str) -> bool {
        self.zip.file_names().any(|n| n == name)
    }

    fn read(&mut self, name: &str, max: u64) -> Result<Vec<u8>, NativeLoadError> {
        let bad = |reason: String| NativeLoadError::Archive {
            path: self.path.clone(),
            reason,
        };
        let mut f = self
            .zip
            .by_name(name)
            .map_err(|e| bad(format!("entry {name}: {e}")))?;
        if f.size() > max {
            return Err(bad(format!(
                "entry {name} is {} bytes, more than {max}",
                f.size()
            )));
        }
        let mut buf = Vec::with_capacity(f.size() as usize);
        f.read_to_end(&mut buf)
            .map_err(|e| bad(format!("entry {name}: {e}")))?;
        Ok(buf)
    }
}

fn read_torchscript_mlp(path: &Path) -> Result<NativeMlp, NativeLoadError> {
    let mut ar = Archive::open(path)?;
    let root = ar.root.clone();
    let unsupported = |found: String| NativeLoadError::UnsupportedArchitecture {
        path: path.to_path_buf(),
        found,
    };
    let bad_const = |reason: String| NativeLoadError::BadConstants {
        path: path.to_path_buf(),
        reason,
    };

    if ar.has(&format!("{root}/byteorder")) {
        let bo = ar.read(&format!("{root}/byteorder"), 64)?;
        if bo.trim_ascii() != b"little" {
            return Err(bad_const(format!(
                "byteorder is {:?}, only little-endian storages are supported",
                String::from_utf8_lossy(&bo)
            )));
        }
    }

    // The top-level class, from data.pkl.
    let data_pkl = ar.read(&format!("{root}/data.pkl"), MAX_TEXT_BYTES)?;
    let top = pickle::load(&data_pkl).map_err(|e| NativeLoadError::Archive {
        path: path.to_path_buf(),
        reason: format!("{root}/data.pkl: {e}"),
    })?;
    let class = match top {
        pickle::Value::Object(c) => c,
        other => {
            return Err(unsupported(format!(
                "{root}/data.pkl holds {}, not a module object",
                other.kind()
            )))
        }
    };
    let (module, class_name) = class.rsplit_once(' ').ok_or_else(|| {
        unsupported(format!(
            "{root}/data.pkl: class name {class:?} has no module"
        ))
    })?;
    let code_name = format!("{root}/code/{}.py", module.replace('.', "/"));
    if !ar.has(&code_name) {
        return Err(NativeLoadError::Archive {
            path: path.to_path_buf(),
            reason: format!("entry {code_name} (code of {module}.{class_name}) is missing"),
        });
    }
    let code = String::from_utf8(ar.read(&code_name, MAX_TEXT_BYTES)?)
        .map_err(|_| unsupported(format!("{code_name} is not UTF-8 text")))?;
    let ops =
        parse_forward(&code, class_name).map_err(|e| unsupported(format!("{code_name} {e}")))?;

    // Constants: a tuple of tensors, CONSTANTS.c<i> being the i-th.
    let const_name = format!("{root}/constants.pkl");
    if !ar.has(&const_name) {
        return Err(NativeLoadError::Archive {
            path: path.to_path_buf(),
            reason: format!("entry {const_name} is missing (the forward uses constants)"),
        });
    }
    let consts = pickle::load(&ar.read(&const_name, MAX_TEXT_BYTES)?)
        .map_err(|e| bad_const(format!("{const_name}: {e}")))?;
    let consts = match consts {
        pickle::Value::Tuple(v) => v,
        other => {
            return Err(bad_const(format!(
                "{const_name} holds {}, not a tuple",
                other.kind()
            )))
        }
    };
    let mut tensor = |idx: usize| -> Result<(Vec<usize>, Vec<f32>), NativeLoadError> {
        let t = match consts.get(idx) {
            Some(pickle::Value::Tensor(t)) => t.clone(),
            Some(other) => {
                return Err(bad_const(format!(
                    "CONSTANTS.c{idx} is {}, not a tensor",
                    other.kind()
                )))
            }
            None => {
                return Err(bad_const(format!(
                    "CONSTANTS.c{idx} does not exist ({} constants)",
                    consts.len()
                )))
            }
        };
        if t.dtype != "FloatStorage" {
            return Err(bad_const(format!(
                "CONSTANTS.c{idx} is a {}; only float32 (FloatStorage) weights are supported",
                t.dtype
            )));
        }
        let name = format!("{root}/constants/{}", t.key);
        let bytes = ar.read(&name, MAX_STORAGE_BYTES)?;
        if bytes.len() != t.storage_numel * 4 {
            return Err(bad_const(format!(
                "storage {name} of CONSTANTS.c{idx}: expected {} bytes ({} float32), got {}",
                t.storage_numel * 4,
                t.storage_numel,
                bytes.len()
            )));
        }
        let storage: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let vals = t
            .gather(&storage)
            .map_err(|e| bad_const(format!("CONSTANTS.c{idx}: {e}")))?;
        Ok((t.size.clone(), vals))
    };

    let mut layers: Vec<NativeLayer> = Vec::new();
    for op in ops {
        match op {
            Op::Linear { weight, bias, line } => {
                let (wshape, w) = tensor(weight)?;
                if wshape.len() != 2 {
                    return Err(unsupported(format!(
                        "{code_name} line {line}: linear weight CONSTANTS.c{weight} has shape {wshape:?}, expected [out, in]"
                    )));
                }
                let (rows, cols) = (wshape[0], wshape[1]);
                let b = match bias {
                    Some(bi) => {
                        let (bshape, b) = tensor(bi)?;
                        if bshape != [rows] {
                            return Err(unsupported(format!(
                                "{code_name} line {line}: linear bias CONSTANTS.c{bi} has shape {bshape:?}, expected [{rows}]"
                            )));
                        }
                        b
                    }
                    None => vec![0.0; rows],
                };
                if let Some(prev) = layers.last() {
                    if prev.linear.rows() != cols {
                        return Err(unsupported(format!(
                            "{code_name} line {line}: linear of input width {cols} after a layer of width {}",
                            prev.linear.rows()
                        )));
                    }
                }
                let linear = Linear::new(rows, cols, &w, &b)
                    .map_err(|e| bad_const(format!("CONSTANTS.c{weight}: {e}")))?;
                layers.push(NativeLayer {
                    linear,
                    activation: Activation::Identity,
                });
            }
            Op::Act { act, line } => match layers.last_mut() {
                Some(l) if l.activation == Activation::Identity => l.activation = act,
                _ => return Err(unsupported(format!(
                    "{code_name} line {line}: activation {act:?} not directly after a linear layer"
                ))),
            },
        }
    }
    if layers.is_empty() {
        return Err(unsupported(format!(
            "{code_name}: forward has no linear layer"
        )));
    }
    Ok(NativeMlp { layers })
}

#[derive(Debug)]
enum Op {
    Linear {
        weight: usize,
        bias: Option<usize>,
        line: usize,
    },
    Act {
        act: Activation,
        line: usize,
    },
}

/// Parses `class <class_name>`'s `forward` into a chain of ops. The error says what was
/// found and where (1-based line).
fn parse_forward(code: &str, class_name: &str) -> Result<Vec<Op>, String> {
    let lines: Vec<&str> = code.lines().collect();
    let indent = |l: &str| l.len() - l.trim_start().len();
    let class_at = lines
        .iter()
        .position(|l| {
            l.trim_start().strip_prefix("class ").is_some_and(|r| {
                r.starts_with(class_name) && r[class_name.len()..].starts_with(['(', ':'])
            })
        })
        .ok_or_else(|| format!("has no class {class_name}"))?;
    let class_indent = indent(lines[class_at]);
    let def_at = (class_at + 1..lines.len())
        .take_while(|&i| lines[i].trim().is_empty() || indent(lines[i]) > class_indent)
        .find(|&i| lines[i].trim_start().starts_with("def forward("))
        .ok_or_else(|| format!("class {class_name} has no forward"))?;
    // The signature may span lines; it ends at the first line ending with ':'.
    let mut sig = String::new();
    let mut i = def_at;
    loop {
        if i >= lines.len() {
            return Err(format!(
                "line {}: unterminated forward signature",
                def_at + 1
            ));
        }
        sig.push_str(lines[i].trim());
        sig.push(' ');
        i += 1;
        if lines[i - 1].trim_end().ends_with(':') {
            break;
        }
    }
    let params = sig
        .strip_prefix("def forward(")
        .and_then(|s| s.rsplit_once(')'))
        .map(|(p, _)| p)
        .ok_or_else(|| {
            format!(
                "line {}: cannot read the forward signature {sig:?}",
                def_at + 1
            )
        })?;
    let params: Vec<&str> = params
        .split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
        .collect();
    if params.len() != 2 {
        return Err(format!(
            "line {}: forward takes {} arguments besides self, expected one tensor",
            def_at + 1,
            params.len().saturating_sub(1)
        ));
    }
    let mut cur = params[1]
        .split(':')
        .next()
        .unwrap_or_default()
        .trim()
        .to_string();
    let def_indent = indent(lines[def_at]);
    let mut ops = Vec::new();
    let mut returned = false;
    while i < lines.len() {
        let raw = lines[i];
        let lineno = i + 1;
        i += 1;
        let l = raw.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        if indent(raw) <= def_indent {
            break;
        }
        if returned {
            return Err(format!("line {lineno}: code after return: `{l}`"));
        }
        let (lhs, call) = if let Some(v) = l.strip_prefix("return ") {
            let v = v.trim();
            returned = true;
            if v == cur {
                continue;
            }
            if !v.starts_with("torch.") {
                return Err(format!(
                    "line {lineno}: returns `{v}`, not the last layer's output `{cur}`"
                ));
            }
            ("<returned>", v)
        } else {
            let (lhs, rhs) = l
                .split_once(" = ")
                .ok_or_else(|| format!("line {lineno}: `{l}`"))?;
            (lhs.split(':').next().unwrap_or_default().trim(), rhs.trim())
        };
        if call.contains("self") {
            return Err(format!(
                "line {lineno}: `{l}` uses an attribute of self (an unfrozen module: the native \
                 path reads torch.jit.freeze exports)"
            ));
        }
        let (func, args) = call
            .strip_suffix(')')
            .and_then(|c| c.split_once('('))
            .ok_or_else(|| format!("line {lineno}: `{l}` is not a call"))?;
        let args: Vec<&str> = args.split(',').map(str::trim).collect();
        if args.first() != Some(&cur.as_str()) {
            return Err(format!(
                "line {lineno}: `{l}` does not take the previous output `{cur}` first (not a plain chain)"
            ));
        }
        let constant = |a: &str| -> Result<usize, String> {
            a.strip_prefix("CONSTANTS.c")
                .and_then(|n| n.parse().ok())
                .ok_or_else(|| {
                    format!("line {lineno}: `{l}`: argument `{a}` is not a frozen constant")
                })
        };
        match func {
            "torch.flatten" => {
                // Of a [B, d] input, flatten from dim 1 is the identity.
                if !(args.len() >= 2 && args[1] == "1" && args.get(2).is_none_or(|a| *a == "-1")) {
                    return Err(format!(
                        "line {lineno}: `{l}` (only flatten(x, 1) is supported)"
                    ));
                }
            }
            "torch.linear" => {
                // linear(x, w) when the layer had bias=False.
                if !(args.len() == 2 || args.len() == 3) {
                    return Err(format!(
                        "line {lineno}: `{l}`: linear with {} arguments",
                        args.len()
                    ));
                }
                let weight = constant(args[1])?;
                let bias = match args.get(2) {
                    None | Some(&"None") => None,
                    Some(b) => Some(constant(b)?),
                };
                ops.push(Op::Linear {
                    weight,
                    bias,
                    line: lineno,
                });
            }
            "torch.relu" | "torch.relu_" | "torch.tanh" | "torch.tanh_" => {
                if args.len() != 1 {
                    return Err(format!("line {lineno}: `{l}`"));
                }
                let act = if func.starts_with("torch.relu") {
                    Activation::Relu
                } else {
                    Activation::Tanh
                };
                ops.push(Op::Act { act, line: lineno });
            }
            other => return Err(format!("line {lineno}: `{l}` calls {other}")),
        }
        cur = lhs.to_string();
    }
    if !returned {
        return Err("forward has no return of the chain's output".into());
    }
    Ok(ops)
}

/// The subset of the pickle protocol (2) that TorchScript archives use for `data.pkl` and
/// `constants.pkl`.
mod pickle {
    use std::collections::HashMap;

    /// A tensor record: `_rebuild_tensor_v2(storage, offset, size, stride, ...)`.
    #[derive(Clone, Debug)]
    pub(super) struct TensorRef {
        pub dtype: String,
        pub key: String,
        pub storage_numel: usize,
        pub offset: usize,
        pub size: Vec<usize>,
        pub stride: Vec<usize>,
    }

    impl TensorRef {
        /// The tensor's elements in row-major order.
        pub fn gather(&self, storage: &[f32]) -> Result<Vec<f32>, String> {
            if self.size.len() != self.stride.len() {
                return Err(format!(
                    "size {:?} and stride {:?} differ in rank",
                    self.size, self.stride
                ));
            }
            let numel: usize = self.size.iter().product();
            if numel == 0 {
                return Ok(Vec::new());
            }
            let last: usize = self.offset
                + self
                    .size
                    .iter()
                    .zip(&self.stride)
                    .map(|(n, s)| (n - 1) * s)
                    .sum::<usize>();
            if last >= storage.len() {
                return Err(format!(
                    "offset {} size {:?} stride {:?} reaches element {last} of a storage of {}",
                    self.offset,
                    self.size,
                    self.stride,
                    storage.len()
                ));
            }
            let mut out = Vec::with_capacity(numel);
            let mut idx = vec![0usize; self.size.len()];
            for _ in 0..numel {
                let at = self.offset
                    + idx
                        .iter()
                        .zip(&self.stride)
                        .map(|(i, s)| i * s)
                        .sum::<usize>();
                out.push(storage[at]);
                for d in (0..idx.len()).rev() {
                    idx[d] += 1;
                    if idx[d] < self.size[d] {
                        break;
                    }
                    idx[d] = 0;
                }
            }
            Ok(out)
        }
    }

    #[derive(Clone, Debug)]
    pub(super) enum Value {
        Mark,
        None,
        Bool,
        Int(i64),
        Float,
        Str(String),
        Tuple(Vec<Value>),
        List(Vec<Value>),
        Dict(Vec<(Value, Value)>),
        /// `module name`, from GLOBAL.
        Global(String),
        /// A persistent storage id: (dtype, key, numel).
        Storage(String, String, usize),
        Tensor(TensorRef),
        /// An instance of a class (`module name`), from NEWOBJ.
        Object(String),
    }

    impl Value {
        pub fn kind(&self) -> &'static str {
            match self {
                Value::Mark => "a mark",
                Value::None => "None",
                Value::Bool => "a bool",
                Value::Int(_) => "an int",
                Value::Float => "a float",
                Value::Str(_) => "a string",
                Value::Tuple(_) => "a tuple",
                Value::List(_) => "a list",
                Value::Dict(_) => "a dict",
                Value::Global(_) => "a global",
                Value::Storage(..) => "a storage",
                Value::Tensor(_) => "a tensor",
                Value::Object(_) => "an object",
            }
        }
    }

    struct Reader<'a> {
        b: &'a [u8],
        pos: usize,
    }

    impl<'a> Reader<'a> {
        fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
            if self.b.len() - self.pos < n {
                return Err(format!("truncated at byte {} (wanted {n} more)", self.pos));
            }
            let s = &self.b[self.pos..self.pos + n];
            self.pos += n;
            Ok(s)
        }
        fn u8(&mut self) -> Result<u8, String> {
            Ok(self.take(1)?[0])
        }
        fn u16(&mut self) -> Result<u16, String> {
            let s = self.take(2)?;
            Ok(u16::from_le_bytes([s[0], s[1]]))
        }
        fn u32(&mut self) -> Result<u32, String> {
            let s = self.take(4)?;
            Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
        }
        fn u64(&mut self) -> Result<u64, String> {
            let s = self.take(8)?;
            Ok(u64::from_le_bytes(s.try_into().unwrap()))
        }
        fn line(&mut self) -> Result<String, String> {
            let rest = &self.b[self.pos..];
            let n = rest
                .iter()
                .position(|&c| c == b'\n')
                .ok_or_else(|| format!("unterminated line at byte {}", self.pos))?;
            let s = String::from_utf8_lossy(&rest[..n]).into_owned();
            self.pos += n + 1;
            Ok(s)
        }
        fn str(&mut self, n: usize) -> Result<String, String> {
            let at = self.pos;
            String::from_utf8(self.take(n)?.to_vec())
                .map_err(|_| format!("invalid UTF-8 string at byte {at}"))
        }
    }

    fn as_usize(v: &Value, what: &str) -> Result<usize, String> {
        match v {
            Value::Int(i) if *i >= 0 => Ok(*i as usize),
            other => Err(format!(
                "{what} is {}, expected a non-negative int",
                other.kind()
            )),
        }
    }

    fn as_usizes(v: &Value, what: &str) -> Result<Vec<usize>, String> {
        match v {
            Value::Tuple(items) | Value::List(items) => {
                items.iter().map(|x| as_usize(x, what)).collect()
            }
            other => Err(format!(
                "{what} is {}, expected a tuple of ints",
                other.kind()
            )),
        }
    }

    fn reduce(callable: Value, args: Value) -> Result<Value, String> {
        let args = match args {
            Value::Tuple(a) => a,
            other => {
                return Err(format!(
                    "REDUCE arguments are {}, not a tuple",
                    other.kind()
                ))
            }
        };
        match callable {
            Value::Global(g) if g == "torch._utils _rebuild_tensor_v2" => {
                if args.len() < 4 {
                    return Err(format!("_rebuild_tensor_v2 with {} arguments", args.len()));
                }
                let (dtype, key, storage_numel) = match &args[0] {
                    Value::Storage(d, k, n) => (d.clone(), k.clone(), *n),
                    other => return Err(format!("tensor storage is {}", other.kind())),
                };
                Ok(Value::Tensor(TensorRef {
                    dtype,
                    key,
                    storage_numel,
                    offset: as_usize(&args[1], "storage offset")?,
                    size: as_usizes(&args[2], "tensor size")?,
                    stride: as_usizes(&args[3], "tensor stride")?,
                }))
            }
            Value::Global(g) if g == "collections OrderedDict" => Ok(Value::Dict(Vec::new())),
            Value::Global(g) => Err(format!("unsupported callable {g}")),
            other => Err(format!("REDUCE of {}", other.kind())),
        }
    }

    /// Runs the pickle program `b` and returns its result.
    pub(super) fn load(b: &[u8]) -> Result<Value, String> {
        let mut r = Reader { b, pos: 0 };
        let mut stack: Vec<Value> = Vec::new();
        let mut memo: HashMap<u32, Value> = HashMap::new();
        let pop = |stack: &mut Vec<Value>, at: usize| {
            stack
                .pop()
                .ok_or_else(|| format!("stack underflow at byte {at}"))
        };
        let pop_mark = |stack: &mut Vec<Value>, at: usize| -> Result<Vec<Value>, String> {
            let m = stack
                .iter()
                .rposition(|v| matches!(v, Value::Mark))
                .ok_or_else(|| format!("no mark at byte {at}"))?;
            let items = stack.split_off(m + 1);
            stack.pop();
            Ok(items)
        };
        loop {
            let at = r.pos;
            let op = r.u8()?;
            match op {
                0x80 => {
                    let proto = r.u8()?;
                    if proto > 5 {
                        return Err(format!("pickle protocol {proto}"));
                    }
                }
                0x95 => {
                    r.u64()?;
                }
                b'(' => stack.push(Value::Mark),
                b'.' => return pop(&mut stack, at),
                b'c' => {
                    let module = r.line()?;
                    let name = r.line()?;
                    stack.push(Value::Global(format!("{module} {name}")));
                }
                0x93 => {
                    let name = pop(&mut stack, at)?;
                    let module = pop(&mut stack, at)?;
                    match (module, name) {
                        (Value::Str(m), Value::Str(n)) => {
                            stack.push(Value::Global(format!("{m} {n}")))
                        }
                        _ => return Err(format!("STACK_GLOBAL of non-strings at byte {at}")),
                    }
                }
                b'q' | b'r' | 0x94 => {
                    let idx = match op {
                        b'q' => r.u8()? as u32,
                        b'r' => r.u32()?,
                        _ => memo.len() as u32,
                    };
                    let top = stack
                        .last()
                        .ok_or_else(|| format!("memoize of an empty stack at byte {at}"))?;
                    memo.insert(idx, top.clone());
                }
                b'h' | b'j' => {
                    let idx = if op == b'h' { r.u8()? as u32 } else { r.u32()? };
                    let v = memo
                        .get(&idx)
                        .ok_or_else(|| format!("memo {idx} unset at byte {at}"))?;
                    stack.push(v.clone());
                }
                b'X' => {
                    let n = r.u32()? as usize;
                    stack.push(Value::Str(r.str(n)?));
                }
                0x8c => {
                    let n = r.u8()? as usize;
                    stack.push(Value::Str(r.str(n)?));
                }
                0x8d => {
                    let n = r.u64()? as usize;
                    stack.push(Value::Str(r.str(n)?));
                }
                b'J' => stack.push(Value::Int(r.u32()? as i32 as i64)),
                b'K' => stack.push(Value::Int(r.u8()? as i64)),
                b'M' => stack.push(Value::Int(r.u16()? as i64)),
                0x8a => {
                    let n = r.u8()? as usize;
                    if n > 8 {
                        return Err(format!("LONG1 of {n} bytes at byte {at}"));
                    }
                    let bytes = r.take(n)?;
                    let mut v: i64 = 0;
                    for (k, &byte) in bytes.iter().enumerate() {
                        v |= (byte as i64) << (8 * k);
                    }
                    if n > 0 && n < 8 && bytes[n - 1] & 0x80 != 0 {
                        v -= 1i64 << (8 * n);
                    }
                    stack.push(Value::Int(v));
                }
                b'G' => {
                    r.take(8)?;
                    stack.push(Value::Float);
                }
                b'N' => stack.push(Value::None),
                0x88 | 0x89 => stack.push(Value::Bool),
                b't' => {
                    let items = pop_mark(&mut stack, at)?;
                    stack.push(Value::Tuple(items));
                }
                b')' => stack.push(Value::Tuple(Vec::new())),
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    if stack.len() < n {
                        return Err(format!("stack underflow at byte {at}"));
                    }
                    let items = stack.split_off(stack.len() - n);
                    stack.push(Value::Tuple(items));
                }
                b']' => stack.push(Value::List(Vec::new())),
                b'a' => {
                    let v = pop(&mut stack, at)?;
                    match stack.last_mut() {
                        Some(Value::List(l)) => l.push(v),
                        _ => return Err(format!("APPEND to a non-list at byte {at}")),
                    }
                }
                b'e' => {
                    let items = pop_mark(&mut stack, at)?;
                    match stack.last_mut() {
                        Some(Value::List(l)) => l.extend(items),
                        _ => return Err(format!("APPENDS to a non-list at byte {at}")),
                    }
                }
                b'}' => stack.push(Value::Dict(Vec::new())),
                b's' | b'u' => {
                    let items = if op == b's' {
                        let v = pop(&mut stack, at)?;
                        let k = pop(&mut stack, at)?;
                        vec![k, v]
                    } else {
                        pop_mark(&mut stack, at)?
                    };
                    if items.len() % 2 != 0 {
                        return Err(format!("SETITEMS with an odd item count at byte {at}"));
                    }
                    match stack.last_mut() {
                        Some(Value::Dict(d)) => {
                            let mut it = items.into_iter();
                            while let (Some(k), Some(v)) = (it.next(), it.next()) {
                                d.push((k, v));
                            }
                        }
                        _ => return Err(format!("SETITEM on a non-dict at byte {at}")),
                    }
                }
                b'Q' => {
                    let pid = pop(&mut stack, at)?;
                    let t = match pid {
                        Value::Tuple(t) => t,
                        other => {
                            return Err(format!("persistent id is {} at byte {at}", other.kind()))
                        }
                    };
                    match t.as_slice() {
                        [Value::Str(tag), Value::Global(ty), Value::Str(key), _location, numel]
                            if tag == "storage" =>
                        {
                            let dtype = ty.rsplit(' ').next().unwrap_or_default().to_string();
                            stack.push(Value::Storage(
                                dtype,
                                key.clone(),
                                as_usize(numel, "storage size")?,
                            ));
                        }
                        _ => return Err(format!("unsupported persistent id at byte {at}")),
                    }
                }
                b'R' => {
                    let args = pop(&mut stack, at)?;
                    let callable = pop(&mut stack, at)?;
                    stack.push(reduce(callable, args).map_err(|e| format!("{e} (byte {at})"))?);
                }
                0x81 => {
                    let _args = pop(&mut stack, at)?;
                    match pop(&mut stack, at)? {
                        Value::Global(g) => stack.push(Value::Object(g)),
                        other => return Err(format!("NEWOBJ of {} at byte {at}", other.kind())),
                    }
                }
                b'b' => {
                    // The state of a module object or an OrderedDict: not needed.
                    pop(&mut stack, at)?;
                    if stack.is_empty() {
                        return Err(format!("BUILD on an empty stack at byte {at}"));
                    }
                }
                other => {
                    return Err(format!(
                        "unsupported pickle opcode 0x{other:02x} at byte {at}"
                    ))
                }
            }
            if stack.len() > 1 << 20 {
                return Err("pickle stack grows without bound".into());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FORWARD: &str = "class DeterministicActor(Module):
  __parameters__ = []
  __buffers__ = []
  def forward(self: __torch__.___torch_mangle_12.DeterministicActor,
    obs: Tensor) -> Tensor:
    input = torch.flatten(obs, 1)
    input0 = torch.linear(input, CONSTANTS.c0, CONSTANTS.c1)
    input1 = torch.relu(input0)
    input2 = torch.linear(input1, CONSTANTS.c2, None)
    input3 = torch.tanh(input2)
    _0 = torch.linear(input3, CONSTANTS.c4, CONSTANTS.c5)
    return _0
";

    #[test]
    fn parses_the_exported_forward() {
        let ops = parse_forward(FORWARD, "DeterministicActor").unwrap();
        let s = format!("{ops:?}");
        assert_eq!(ops.len(), 5, "{s}");
        assert!(
            matches!(
                ops[0],
                Op::Linear {
                    weight: 0,
                    bias: Some(1),
                    line: 7
                }
            ),
            "{s}"
        );
        assert!(
            matches!(
                ops[1],
                Op::Act {
                    act: Activation::Relu,
                    ..
                }
            ),
            "{s}"
        );
        assert!(
            matches!(
                ops[2],
                Op::Linear {
                    weight: 2,
                    bias: None,
                    ..
                }
            ),
            "{s}"
        );
        assert!(
            matches!(
                ops[3],
                Op::Act {
                    act: Activation::Tanh,
                    ..
                }
            ),
            "{s}"
        );
        assert!(
            matches!(
                ops[4],
                Op::Linear {
                    weight: 4,
                    bias: Some(5),
                    ..
                }
            ),
            "{s}"
        );
    }

    #[test]
    fn refuses_other_code_naming_line_and_call() {
        let cases = [
            (
                "torch.relu(input0)",
                "torch.sigmoid(input0)",
                "line 8: `input1 = torch.sigmoid(input0)` calls torch.sigmoid",
            ),
            (
                "torch.relu(input0)",
                "torch.relu(input)",
                "line 8: `input1 = torch.relu(input)` does not take the previous output `input0`",
            ),
            ("return _0", "return input3", "returns `input3`"),
            (
                "CONSTANTS.c2, None",
                "weight, None",
                "argument `weight` is not a frozen constant",
            ),
            (
                "CONSTANTS.c2, None",
                "self.w, None",
                "uses an attribute of self (an unfrozen module",
            ),
            (
                "return _0",
                "return torch.tanh(_0)\n    x = torch.relu(_0)",
                "line 13: code after return",
            ),
        ];
        for (from, to, want) in cases {
            let code = FORWARD.replace(from, to);
            let e = parse_forward(&code, "DeterministicActor").unwrap_err();
            assert!(e.contains(want), "{to}: {e}");
        }
        let e = parse_forward(FORWARD, "Other").unwrap_err();
        assert_eq!(e, "has no class Other");
    }

    #[test]
    fn pickle_reads_a_tensor_record() {
        // pickletools of policy/constants.pkl (HalfCheetah), first record, by hand.
        let mut b = vec![0x80, 2, b'('];
        b.extend(b"ctorch._utils\n_rebuild_tensor_v2\nq\x00(");
        b.extend(b"(X\x07\x00\x00\x00storage");
        b.extend(b"ctorch\nFloatStorage\n");
        b.extend(b"X\x01\x00\x00\x000X\x03\x00\x00\x00cpuM\x00\x11tQ");
        b.extend(b"K\x00(M\x00\x01K\x11t(K\x11K\x01t\x89ccollections\nOrderedDict\n)RtR");
        b.extend(b"t.");
        let v = pickle::load(&b).unwrap();
        let pickle::Value::Tuple(items) = v else {
            panic!("{v:?}")
        };
        let pickle::Value::Tensor(t) = &items[0] else {
            panic!("{items:?}")
        };
        assert_eq!(
            (t.dtype.as_str(), t.key.as_str(), t.storage_numel),
            ("FloatStorage", "0", 4352)
        );
        assert_eq!(
            (t.offset, t.size.clone(), t.stride.clone()),
            (0, vec![256, 17], vec![17, 1])
        );
        // A transposed view gathers in row-major order.
        let tr = pickle::TensorRef {
            size: vec![2, 3],
            stride: vec![1, 2],
            storage_numel: 6,
            ..t.clone()
        };
        assert_eq!(
            tr.gather(&[0., 1., 2., 3., 4., 5.]).unwrap(),
            [0., 2., 4., 1., 3., 5.]
        );
        let over = pickle::TensorRef { offset: 1, ..tr };
        assert!(over
            .gather(&[0.; 6])
            .unwrap_err()
            .contains("reaches element 6"));
        // Truncations are errors, never panics.
        for n in 0..b.len() {
            assert!(pickle::load(&b[..n]).is_err(), "prefix of {n} bytes");
        }
    }
}

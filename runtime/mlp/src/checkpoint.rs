//! Atomic, self-checking checkpoints of a [`Trainer`]: weights, Adam's moments, the
//! schedule, the normalisation, the source statistics and the whole replay buffer, so
//! [`load`] continues exactly where [`save`] stopped.
//!
//! # File layout (little endian)
//!
//! ```text
//! b"LUMOSMLP"  u32 version (=1)  u32 0  u64 header_len
//! header: JSON {format, version, config, state, norms, buffer, source, run, blobs: [{name, kind, len}]}
//! blobs: the arrays named in `blobs`, in order (kind "f32" or "f64", `len` elements each)
//! u64 checksum of every byte before it
//! ```
//!
//! A file whose length disagrees with its header is reported as truncated, one whose
//! checksum disagrees as corrupt; either way in one line naming the file. [`save`] writes
//! a temporary sibling, fsyncs it and renames it over the destination.

use std::fs;
use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use crate::buffer::{BufferMeta, ReplayBuffer};
use crate::config::TrainerConfig;
use crate::trainer::{param_shapes, Norms, SourceMeta, TrainState, Trainer};
use crate::MlpError;

const MAGIC: &[u8; 8] = b"LUMOSMLP";
const VERSION: u32 = 1;
const FORMAT: &str = "lumos-mlp-checkpoint";

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Blob {
    name: String,
    kind: String,
    len: u64,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    format: String,
    version: u32,
    config: TrainerConfig,
    state: TrainState,
    norms: Option<Norms>,
    buffer: BufferMeta,
    source: SourceMeta,
    /// The caller's run description ([`Trainer::run_meta`]).
    run: serde_json::Value,
    blobs: Vec<Blob>,
}

const HASH_START: u64 = 0xCBF2_9CE4_8422_2325;

/// One word into the hash of [`checksum`] and [`data_fingerprint`].
fn mix(h: u64, w: u64) -> u64 {
    (h ^ w).wrapping_mul(0x0000_0100_0000_01B3).rotate_left(29)
}

/// A word-at-a-time 64-bit hash (FNV-style multiply-xor), enough to catch truncation,
/// bit rot and partial overwrites; not a cryptographic checksum.
fn checksum(bytes: &[u8]) -> u64 {
    let mut h = HASH_START;
    let mut words = bytes.chunks_exact(8);
    for w in &mut words {
        h = mix(h, u64::from_le_bytes(w.try_into().expect("8 bytes")));
    }
    for &b in words.remainder() {
        h = (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01B3);
    }
    h ^ bytes.len() as u64
}

fn tensor_f32(t: &Tensor) -> Result<Vec<f32>, MlpError> {
    Ok(Vec::<f32>::try_from(t.detach().flatten(0, -1).to_device(Device::Cpu))?)
}

/// Writes the trainer's complete state to `path` atomically.
pub fn save(trainer: &Trainer, path: &Path) -> Result<(), MlpError> {
    let mut f32_blobs = network_blobs(trainer)?;
    f32_blobs.push(("buffer_obs".into(), tensor_f32(trainer.buffer.obs())?));
    f32_blobs.push(("buffer_mask".into(), tensor_f32(trainer.buffer.mask())?));
    let f64_blobs = [("source_sum", &trainer.src_sum), ("source_sumsq", &trainer.src_sumsq)];
    let mut blobs = blob_list(&f32_blobs);
    blobs.extend(f64_blobs.iter().map(|(n, v)| Blob { name: (*n).into(), kind: "f64".into(), len: v.len() as u64 }));
    let header = Header {
        format: FORMAT.into(),
        version: VERSION,
        config: trainer.cfg.clone(),
        state: trainer.state.clone(),
        norms: trainer.norms.clone(),
        buffer: trainer.buffer.meta().clone(),
        source: trainer.src.clone(),
        run: trainer.run_meta.clone(),
        blobs,
    };
    write_atomic(path, &header, &f32_blobs, &f64_blobs)
}

/// The network's own arrays: weights, Adam's moments and the best held-out weights.
fn network_blobs(trainer: &Trainer) -> Result<Vec<(String, Vec<f32>)>, MlpError> {
    let mut f32_blobs: Vec<(String, Vec<f32>)> = Vec::new();
    for (i, p) in trainer.params.iter().enumerate() {
        f32_blobs.push((format!("param{i}"), tensor_f32(p)?));
    }
    for (i, p) in trainer.adam_m.iter().enumerate() {
        f32_blobs.push((format!("adam_m{i}"), tensor_f32(p)?));
    }
    for (i, p) in trainer.adam_v.iter().enumerate() {
        f32_blobs.push((format!("adam_v{i}"), tensor_f32(p)?));
    }
    // The best held-out weights, so a resumed run exports what a straight one would.
    for (i, p) in trainer.best_params.iter().flatten().enumerate() {
        f32_blobs.push((format!("best{i}"), tensor_f32(p)?));
    }
    Ok(f32_blobs)
}

fn blob_list(f32_blobs: &[(String, Vec<f32>)]) -> Vec<Blob> {
    f32_blobs.iter().map(|(n, v)| Blob { name: n.clone(), kind: "f32".into(), len: v.len() as u64 }).collect()
}

/// Frames the JSON `header` and the blobs (in the header's order) with magic, version,
/// length and checksum, and writes the file through a fsynced temporary sibling and a rename.
fn write_atomic(path: &Path, header: &impl Serialize, f32_blobs: &[(String, Vec<f32>)], f64_blobs: &[(&str, &Vec<f64>)]) -> Result<(), MlpError> {
    let werr = |source| MlpError::CheckpointWrite { path: path.to_path_buf(), source };
    let header = serde_json::to_vec(header).map_err(|e| werr(std::io::Error::other(e)))?;
    let mut out: Vec<u8> = Vec::with_capacity(24 + header.len() + f32_blobs.iter().map(|b| b.1.len() * 4).sum::<usize>() + f64_blobs.iter().map(|b| b.1.len() * 8).sum::<usize>() + 8);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&0u32.to_le_bytes());
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(&header);
    for (_, v) in f32_blobs {
        for x in v {
            out.extend_from_slice(&x.to_le_bytes());
        }
    }
    for (_, v) in f64_blobs {
        for x in v.iter() {
            out.extend_from_slice(&x.to_le_bytes());
        }
    }
    let sum = checksum(&out);
    out.extend_from_slice(&sum.to_le_bytes());

    lumos_stats::json_file::write_bytes_atomic(path, &out).map_err(werr)?;
    Ok(())
}

/// Reads a framed file and checks magic, version, header length and checksum: the bytes
/// and where the header ends.
fn read_frame(path: &Path) -> Result<(Vec<u8>, usize), MlpError> {
    let bad = |problem: String| MlpError::Checkpoint { path: path.to_path_buf(), problem };
    let bytes = fs::read(path).map_err(|e| bad(format!("cannot read: {e}")))?;
    if bytes.len() < 24 || &bytes[..8] != MAGIC {
        return Err(bad(format!("not a lumos MLP checkpoint (no {:?} magic; {} bytes)", std::str::from_utf8(MAGIC).unwrap_or(""), bytes.len())));
    }
    let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    if version != VERSION {
        return Err(bad(format!("version {version}, this build reads {VERSION}")));
    }
    let header_len = u64::from_le_bytes(bytes[16..24].try_into().expect("8 bytes")) as usize;
    let header_end = 24usize.checked_add(header_len).filter(|&e| e <= bytes.len()).ok_or_else(|| {
        bad(format!("truncated: {} bytes, but its header alone claims {}", bytes.len(), 24u64.saturating_add(header_len as u64)))
    })?;
    Ok((bytes, header_end))
}

type BlobMaps = (std::collections::HashMap<String, Vec<f32>>, std::collections::HashMap<String, Vec<f64>>);

/// The blobs after the header, once the file's length and checksum agree with them.
fn read_blobs(path: &Path, bytes: &[u8], header_end: usize, blobs: &[Blob]) -> Result<BlobMaps, MlpError> {
    let bad = |problem: String| MlpError::Checkpoint { path: path.to_path_buf(), problem };
    let data_len: u64 = blobs.iter().map(|b| b.len.saturating_mul(if b.kind == "f64" { 8 } else { 4 })).sum();
    let expected = header_end as u64 + data_len + 8;
    if bytes.len() as u64 != expected {
        return Err(bad(format!("truncated or padded: {} bytes, expected {expected} from its header", bytes.len())));
    }
    let body = bytes.len() - 8;
    let stored = u64::from_le_bytes(bytes[body..].try_into().expect("8 bytes"));
    if checksum(&bytes[..body]) != stored {
        return Err(bad("corrupt: checksum mismatch".into()));
    }
    let mut at = header_end;
    let (mut f32s, mut f64s) = (std::collections::HashMap::new(), std::collections::HashMap::new());
    for b in blobs {
        let n = b.len as usize;
        match b.kind.as_str() {
            "f32" => {
                let v = bytes[at..at + 4 * n].chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4"))).collect();
                at += 4 * n;
                f32s.insert(b.name.clone(), v);
            }
            "f64" => {
                let v = bytes[at..at + 8 * n].chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8"))).collect();
                at += 8 * n;
                f64s.insert(b.name.clone(), v);
            }
            k => return Err(bad(format!("blob `{}` has unknown kind `{k}`", b.name))),
        }
    }
    Ok((f32s, f64s))
}

/// Reads a checkpoint and rebuilds the trainer on `device`.
pub fn load(path: &Path, device: Device) -> Result<Trainer, MlpError> {
    let bad = |problem: String| MlpError::Checkpoint { path: path.to_path_buf(), problem };
    let (bytes, header_end) = read_frame(path)?;
    let header: Header = serde_json::from_slice(&bytes[24..header_end]).map_err(|e| bad(format!("header is not valid: {e}")))?;
    let (mut f32s, mut f64s) = read_blobs(path, &bytes, header_end, &header.blobs)?;
    if header.format != FORMAT {
        return Err(bad(format!("field `format` is `{}`, expected `{FORMAT}`", header.format)));
    }
    let cfg = header.config;
    cfg.validate().map_err(|e| bad(e.to_string()))?;
    let mut take32 = |name: &str, len: usize| take_f32(&mut f32s, path, name, len);
    let (params, adam_m, adam_v, best_params) = network_tensors(&cfg, header.state.best.is_some(), &header.blobs, &mut take32, device)?;
    let (s, h, d_t, d_s) = (cfg.sequences, cfg.horizon, cfg.d_t, cfg.d_s);
    let meta = header.buffer;
    let k = meta.quota;
    if meta.slots.len() != s || meta.committed.len() != s || header.source.rollouts.len() != s || header.source.committed.len() != s {
        return Err(bad(format!("buffer/source bookkeeping does not have {s} sequences")));
    }
    if let Some(j) = meta.slots.iter().position(|v| v.len() != k) {
        return Err(bad(format!("sequence {j} does not have quota {k} slots")));
    }
    let obs = Tensor::from_slice(&take32("buffer_obs", s * k * h * d_t)?).view([(s * k) as i64, h as i64, d_t as i64]).to_device(device);
    let mask = Tensor::from_slice(&take32("buffer_mask", s * k)?).view([s as i64, k as i64]).to_device(device);
    let mut take64 = |name: &str| -> Result<Vec<f64>, MlpError> {
        let v = f64s.remove(name).ok_or_else(|| bad(format!("blob `{name}` is missing")))?;
        if v.len() != s * h * d_s {
            return Err(bad(format!("blob `{name}` has {} values, expected {}", v.len(), s * h * d_s)));
        }
        Ok(v)
    };
    let src_sum = take64("source_sum")?;
    let src_sumsq = take64("source_sumsq")?;
    check_norms(header.norms.as_ref(), d_t, d_s, path)?;
    let buffer = ReplayBuffer::from_parts(s, h, d_t, meta, obs, mask);
    let mut t = Trainer::from_parts(cfg, device, buffer, src_sum, src_sumsq, header.source, header.norms, params, adam_m, adam_v, best_params, header.state)?;
    t.set_run_meta(header.run);
    Ok(t)
}

/// Blob `name` of `len` values, taken out of `f32s`.
fn take_f32(f32s: &mut std::collections::HashMap<String, Vec<f32>>, path: &Path, name: &str, len: usize) -> Result<Vec<f32>, MlpError> {
    let bad = |problem: String| MlpError::Checkpoint { path: path.to_path_buf(), problem };
    let v = f32s.remove(name).ok_or_else(|| bad(format!("blob `{name}` is missing")))?;
    if v.len() != len {
        return Err(bad(format!("blob `{name}` has {} values, expected {len}", v.len())));
    }
    Ok(v)
}

/// A header's normalisation must have the data's widths.
fn check_norms(norms: Option<&Norms>, d_t: usize, d_s: usize, path: &Path) -> Result<(), MlpError> {
    let ok = norms.is_none_or(|n| n.input.as_ref().is_none_or(|(m, sd)| m.len() == d_t && sd.len() == d_t) && n.output.as_ref().is_none_or(|(m, sd)| m.len() == d_s && sd.len() == d_s));
    if ok {
        Ok(())
    } else {
        Err(MlpError::Checkpoint { path: path.to_path_buf(), problem: "field `norms` does not match d_t/d_s".into() })
    }
}

type Network = (Vec<Tensor>, Vec<Tensor>, Vec<Tensor>, Option<Vec<Tensor>>);

/// Weights, Adam's moments and, when the state records a best evaluation (`has_best`)
/// and `blobs` carry its weights, the best weights, shaped for `cfg`.
fn network_tensors(cfg: &TrainerConfig, has_best: bool, blobs: &[Blob], take: &mut dyn FnMut(&str, usize) -> Result<Vec<f32>, MlpError>, device: Device) -> Result<Network, MlpError> {
    let with_best = has_best && blobs.iter().any(|b| b.name == "best0");
    let shapes = param_shapes(cfg);
    let mut tensors = |prefix: &str| -> Result<Vec<Tensor>, MlpError> {
        shapes
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let n: i64 = s.iter().product();
                let v = take(&format!("{prefix}{i}"), n as usize)?;
                Ok(Tensor::from_slice(&v).view(s.as_slice()).to_device(device))
            })
            .collect()
    };
    let params: Vec<Tensor> = tensors("param")?.into_iter().map(|t| t.set_requires_grad(true)).collect();
    let adam_m = tensors("adam_m")?;
    let adam_v = tensors("adam_v")?;
    let best = if with_best { Some(tensors("best")?) } else { None };
    Ok((params, adam_m, adam_v, best))
}

const NETWORK_FORMAT: &str = "lumos-mlp-network";

/// The header of a network file: a trained network without its data.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct NetworkHeader {
    format: String,
    version: u32,
    /// [`data_fingerprint`] of the data it was trained on, in hex.
    data: String,
    config: TrainerConfig,
    state: TrainState,
    norms: Option<Norms>,
    blobs: Vec<Blob>,
}

/// A fingerprint of a trainer's data (the replay buffer's observations and mask, and the
/// source statistics): networks trained on it may be restored onto any trainer with the
/// same fingerprint ([`load_network`]).
pub fn data_fingerprint(trainer: &Trainer) -> Result<u64, MlpError> {
    let mut h = HASH_START;
    for v in [tensor_f32(trainer.buffer.obs())?, tensor_f32(trainer.buffer.mask())?] {
        h = v.iter().fold(mix(h, v.len() as u64), |h, x| mix(h, u64::from(x.to_bits())));
    }
    for v in [&trainer.src_sum, &trainer.src_sumsq] {
        h = v.iter().fold(mix(h, v.len() as u64), |h, x| mix(h, x.to_bits()));
    }
    Ok(h)
}

/// Writes `trainer`'s network (weights, Adam's moments, best weights, schedule state and
/// normalisation, a few MB at most) without its data to `path` atomically, tagged with
/// the data's fingerprint `data` ([`data_fingerprint`]). The layout is a checkpoint's
/// with format `lumos-mlp-network` and no buffer or source blobs.
pub fn save_network(trainer: &Trainer, data: u64, path: &Path) -> Result<(), MlpError> {
    let f32_blobs = network_blobs(trainer)?;
    let header = NetworkHeader {
        format: NETWORK_FORMAT.into(),
        version: VERSION,
        data: format!("{data:016x}"),
        config: trainer.cfg.clone(),
        state: trainer.state.clone(),
        norms: trainer.norms.clone(),
        blobs: blob_list(&f32_blobs),
    };
    write_atomic(path, &header, &f32_blobs, &[])
}

/// Restores a network written by [`save_network`] onto `onto`, which must hold the same
/// data (fingerprint `data`) and have the same configuration; `onto` is unchanged on any
/// error, each a one-line [`MlpError::Checkpoint`] naming the file.
pub fn load_network(onto: &mut Trainer, data: u64, path: &Path) -> Result<(), MlpError> {
    let bad = |problem: String| MlpError::Checkpoint { path: path.to_path_buf(), problem };
    let (bytes, header_end) = read_frame(path)?;
    let header: NetworkHeader = serde_json::from_slice(&bytes[24..header_end]).map_err(|e| bad(format!("header is not a network file's: {e}")))?;
    let (mut f32s, _) = read_blobs(path, &bytes, header_end, &header.blobs)?;
    if header.format != NETWORK_FORMAT {
        return Err(bad(format!("field `format` is `{}`, expected `{NETWORK_FORMAT}`", header.format)));
    }
    let want = format!("{data:016x}");
    if header.data != want {
        return Err(bad(format!("trained on other data (fingerprint {}, this run's is {want})", header.data)));
    }
    if header.config != onto.cfg {
        return Err(bad("trained under another configuration than this network's".into()));
    }
    check_norms(header.norms.as_ref(), onto.cfg.d_t, onto.cfg.d_s, path)?;
    let mut take32 = |name: &str, len: usize| take_f32(&mut f32s, path, name, len);
    let (params, adam_m, adam_v, best) = network_tensors(&onto.cfg, header.state.best.is_some(), &header.blobs, &mut take32, onto.device)?;
    onto.install_network(header.norms, params, adam_m, adam_v, best, header.state);
    Ok(())
}

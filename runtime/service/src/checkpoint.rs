//! Crash-safe checkpoints of a LUMOS-LIN calibration, and `--resume` from them.
//!
//! - [`LinCheckpoint`]: everything a killed run had finished — the action sequences, the
//!   completed chunks (which rollouts of which sequence in which role), the merged per-step
//!   accumulators of exactly those chunks, and their sample accounting — plus a
//!   [`RunFingerprint`] of the settings that decide which samples a run draws.
//! - [`CheckpointingSink`]: wraps [`LinSink`]; on every committed chunk it records the chunk
//!   and its samples, and every N chunks or T seconds writes the checkpoint atomically
//!   (temporary sibling, fsync, rename, directory fsync), so a reader — the resumed run —
//!   sees the previous checkpoint or the new one, never a torn file.
//! - [`remaining_chunks`]: the plan's chunks minus the completed ones. Rollout `i` of
//!   sequence `j` in role `r` always starts from the seed tuple `(seed, r, j, i)`, so the
//!   resumed run samples exactly the rollouts the killed one had not finished, whatever the
//!   chunking or `--sims`: the final statistics hold every target sample once.
//!
//! File layout: one header line of JSON (`format`, `version`, `bytes`, `fnv1a64` of the
//! body), then the body JSON. A truncated file fails the length check, a corrupted one
//! the checksum, before any field is trusted.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use lumos_stats::accumulate::StepAccumulator;
use lumos_wire::Role;
use serde::{Deserialize, Serialize};

use crate::calibrate::LinSink;
use crate::sampler::{Accounting, AddOutcome, ChunkMeta, ChunkSink, ChunkSpec, SinkError};
use crate::stress::LatencyProbe;

/// The `format` of a LUMOS-LIN checkpoint's header line.
pub const FORMAT: &str = "lumos-lin-checkpoint";
/// Version of the body layout.
pub const VERSION: u32 = 1;

/// Errors of reading, writing or resuming from a checkpoint.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The file could not be read.
    #[error("cannot read checkpoint {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// The file is not a complete, intact checkpoint.
    #[error("checkpoint {path} is corrupt: {problem}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
    /// The file (or its temporary sibling) could not be written or renamed.
    #[error("cannot write checkpoint {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// The checkpoint was written by a run with other settings.
    #[error("checkpoint {path} was written with {field} = {checkpoint}, this run has {run}; resume with the same settings")]
    Mismatch {
        /// The file.
        path: PathBuf,
        /// The setting (as its flag).
        field: &'static str,
        /// Its value in the checkpoint.
        checkpoint: String,
        /// Its value in this run.
        run: String,
    },
}

/// The settings that decide which samples a calibration draws. A resume must match all
/// of them (fit-only settings such as `--ridge` may differ).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunFingerprint {
    /// Method (`lin`).
    pub method: String,
    /// Task label (`rotated-swimmer`, or `user:<target_env>`).
    pub task: String,
    /// Registered source of a user's target.
    pub source: Option<String>,
    /// Run seed.
    pub seed: u64,
    /// Target rollouts per sequence.
    pub rollouts: u64,
    /// Source rollouts per sequence.
    pub source_rollouts: u64,
    /// Action sequences.
    pub sequences: usize,
    /// Observations per rollout (resolved).
    pub horizon: usize,
    /// `random` or `source`.
    pub actions: String,
    /// `cpu` or `warp` (their physics agree only in distribution on contact-rich tasks).
    pub backend: String,
    /// Target dimension.
    pub d_t: usize,
    /// Source dimension.
    pub d_s: usize,
    /// Action dimension.
    pub act_dim: usize,
}

impl RunFingerprint {
    /// The first field that differs from `run`, as (flag, checkpoint's value, run's value).
    pub fn first_difference(&self, run: &RunFingerprint) -> Option<(&'static str, String, String)> {
        macro_rules! cmp {
            ($($f:ident => $flag:literal),* $(,)?) => {
                $( if self.$f != run.$f { return Some(($flag, format!("{:?}", self.$f), format!("{:?}", run.$f))); } )*
            };
        }
        cmp!(method => "--method", task => "--task", source => "--source", backend => "--backend",
             seed => "--seed", actions => "--actions", sequences => "--sequences", horizon => "--horizon",
             rollouts => "--rollouts", source_rollouts => "--source-rollouts",
             d_t => "target obs_dim", d_s => "source obs_dim", act_dim => "act_dim");
        None
    }
}

/// A completed chunk: rollouts `rollout_begin..rollout_begin + worlds` of sequence `job`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DoneChunk {
    /// Sequence index.
    pub job: usize,
    /// `target` or `source`.
    pub role: RoleName,
    /// First rollout.
    pub rollout_begin: u64,
    /// Rollouts.
    pub worlds: u32,
}

/// A role as it is written in a checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RoleName {
    /// The target task.
    Target,
    /// The source task.
    Source,
}

impl From<Role> for RoleName {
    fn from(r: Role) -> Self {
        match r {
            Role::Target => RoleName::Target,
            Role::Source => RoleName::Source,
        }
    }
}
impl From<RoleName> for Role {
    fn from(r: RoleName) -> Self {
        match r {
            RoleName::Target => Role::Target,
            RoleName::Source => Role::Source,
        }
    }
}

/// The merged accumulator of one (sequence, role) over the completed chunks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AccumulatorState {
    /// Sequence index.
    pub job: usize,
    /// Role.
    pub role: RoleName,
    /// Per-step sums (restored bit for bit).
    pub acc: StepAccumulator,
}

/// Everything a calibration had completed when the checkpoint was written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinCheckpoint {
    /// The run's sample-deciding settings.
    pub fingerprint: RunFingerprint,
    /// The action sequences (source-anchored ones came from a policy rollout; a resume
    /// reuses them instead of rolling the policy out again).
    pub sequences: Vec<Vec<f32>>,
    /// Completed chunks.
    pub done: Vec<DoneChunk>,
    /// Accumulators of exactly the completed chunks.
    pub accumulators: Vec<AccumulatorState>,
    /// Target accounting of the completed chunks.
    pub target: Accounting,
    /// Source accounting of the completed chunks.
    pub source: Accounting,
    /// Seconds of sampling that produced them (over all earlier attempts).
    pub sampling_s: f64,
    /// How many earlier runs this checkpoint has been resumed through.
    pub resumes: u32,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    format: String,
    version: u32,
    bytes: u64,
    fnv1a64: String,
}

fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

impl LinCheckpoint {
    /// Writes the checkpoint to `path` atomically.
    pub fn save(&self, path: &Path) -> Result<(), CheckpointError> {
        let werr = |source| CheckpointError::Write { path: path.to_path_buf(), source };
        let body = serde_json::to_vec(self).map_err(|e| werr(std::io::Error::other(e)))?;
        let header = Header { format: FORMAT.into(), version: VERSION, bytes: body.len() as u64, fnv1a64: format!("{:016x}", fnv1a64(&body)) };
        let mut bytes = serde_json::to_vec(&header).map_err(|e| werr(std::io::Error::other(e)))?;
        bytes.push(b'\n');
        bytes.extend_from_slice(&body);
        lumos_stats::json_file::write_bytes_atomic(path, &bytes).map_err(werr)?;
        Ok(())
    }

    /// Reads and checks a checkpoint: header, length, checksum, fields, and that the
    /// accumulators hold exactly the samples the accounting says.
    pub fn load(path: &Path) -> Result<LinCheckpoint, CheckpointError> {
        let bytes = fs::read(path).map_err(|source| CheckpointError::Read { path: path.to_path_buf(), source })?;
        let bad = |problem: String| CheckpointError::Corrupt { path: path.to_path_buf(), problem };
        let nl = bytes.iter().position(|b| *b == b'\n').ok_or_else(|| bad(format!("no header line ({} bytes)", bytes.len())))?;
        let header: Header = serde_json::from_slice(&bytes[..nl]).map_err(|e| bad(format!("header: {e}")))?;
        if header.format != FORMAT {
            return Err(bad(format!("format is '{}', expected '{FORMAT}'", header.format)));
        }
        if header.version != VERSION {
            return Err(bad(format!("version {}, this lumos reads {VERSION}", header.version)));
        }
        let body = &bytes[nl + 1..];
        if body.len() as u64 != header.bytes {
            return Err(bad(format!("truncated or padded: body has {} bytes, header says {}", body.len(), header.bytes)));
        }
        let sum = format!("{:016x}", fnv1a64(body));
        if sum != header.fnv1a64 {
            return Err(bad(format!("checksum mismatch (fnv1a64 {sum}, header says {})", header.fnv1a64)));
        }
        let ck: LinCheckpoint = serde_json::from_slice(body).map_err(|e| bad(format!("body: {e}")))?;
        ck.check().map_err(bad)?;
        Ok(ck)
    }

    /// Internal consistency: one accumulator per (sequence, role) of the right shape, no
    /// chunk twice, and per role the accumulated samples equal the accounting's.
    fn check(&self) -> Result<(), String> {
        let f = &self.fingerprint;
        if self.sequences.len() != f.sequences {
            return Err(format!("{} action sequences, fingerprint says {}", self.sequences.len(), f.sequences));
        }
        let mut seen = BTreeMap::new();
        for a in &self.accumulators {
            let dim = if a.role == RoleName::Target { f.d_t } else { f.d_s };
            if a.job >= f.sequences || a.acc.horizon() != f.horizon || a.acc.dim() != dim {
                return Err(format!("accumulator of sequence {} ({:?}) has horizon {} dim {}, expected sequence < {}, horizon {}, dim {dim}", a.job, a.role, a.acc.horizon(), a.acc.dim(), f.sequences, f.horizon));
            }
            if seen.insert((a.job, a.role), ()).is_some() {
                return Err(format!("two accumulators for sequence {} ({:?})", a.job, a.role));
            }
        }
        if seen.len() != 2 * f.sequences {
            return Err(format!("{} accumulators, expected {}", seen.len(), 2 * f.sequences));
        }
        ranges_by_stream(&self.done, f).map_err(|e| e.to_string())?;
        for (role, acct) in [(RoleName::Target, &self.target), (RoleName::Source, &self.source)] {
            let in_acc: u64 = self.accumulators.iter().filter(|a| a.role == role).map(|a| a.acc.samples()).sum();
            let rollouts: u64 = self.done.iter().filter(|d| d.role == role).map(|d| d.worlds as u64).sum();
            if in_acc != acct.accumulated || rollouts != acct.rollouts || acct.sent != rollouts * f.horizon as u64 || acct.sent != acct.accumulated + acct.rejected.nonfinite {
                return Err(format!(
                    "{role:?}: accumulators hold {in_acc} samples of {rollouts} rollouts, accounting says accumulated {} of {} rollouts (sent {}, non-finite {})",
                    acct.accumulated, acct.rollouts, acct.sent, acct.rejected.nonfinite
                ));
            }
        }
        Ok(())
    }

    /// Fails with the first setting of `run` that differs from the checkpoint's.
    pub fn check_matches(&self, path: &Path, run: &RunFingerprint) -> Result<(), CheckpointError> {
        match self.fingerprint.first_difference(run) {
            Some((field, checkpoint, run)) => Err(CheckpointError::Mismatch { path: path.to_path_buf(), field, checkpoint, run }),
            None => Ok(()),
        }
    }
}

/// Completed rollout ranges per (sequence, role), sorted; overlapping or out-of-plan
/// ranges (a sample counted twice) are an error.
fn ranges_by_stream(done: &[DoneChunk], f: &RunFingerprint) -> Result<BTreeMap<(usize, RoleName), Vec<(u64, u64)>>, String> {
    let mut by: BTreeMap<(usize, RoleName), Vec<(u64, u64)>> = BTreeMap::new();
    for d in done {
        let total = if d.role == RoleName::Target { f.rollouts } else { f.source_rollouts };
        let end = d.rollout_begin.checked_add(d.worlds as u64).ok_or("rollout range overflows")?;
        if d.job >= f.sequences || d.worlds == 0 || end > total {
            return Err(format!("completed chunk {d:?} lies outside the plan ({} sequences, {total} rollouts)", f.sequences));
        }
        by.entry((d.job, d.role)).or_default().push((d.rollout_begin, end));
    }
    for ((job, role), v) in by.iter_mut() {
        v.sort_unstable();
        if let Some(w) = v.windows(2).find(|w| w[1].0 < w[0].1) {
            return Err(format!("sequence {job} ({role:?}): completed rollouts {:?} and {:?} overlap", w[0], w[1]));
        }
    }
    Ok(by)
}

/// The parts of `plan` not covered by `done`, in plan order (ranges split as needed).
pub fn remaining_chunks(plan: &[ChunkSpec], done: &[DoneChunk], f: &RunFingerprint) -> Result<Vec<ChunkSpec>, String> {
    let by = ranges_by_stream(done, f)?;
    let mut out = Vec::new();
    for c in plan {
        let (mut b, e) = (c.rollout_begin, c.rollout_begin + c.worlds as u64);
        let covered = by.get(&(c.job, c.role.into())).map(Vec::as_slice).unwrap_or(&[]);
        for &(db, de) in covered {
            if de <= b || db >= e {
                continue;
            }
            if db > b {
                out.push(ChunkSpec { job: c.job, role: c.role, rollout_begin: b, worlds: (db - b) as u32 });
            }
            b = b.max(de);
        }
        if b < e {
            out.push(ChunkSpec { job: c.job, role: c.role, rollout_begin: b, worlds: (e - b) as u32 });
        }
    }
    Ok(out)
}

/// When to write a checkpoint.
#[derive(Debug, Clone)]
pub struct CheckpointPolicy {
    /// Where.
    pub path: PathBuf,
    /// After this many newly completed chunks (`None`: by time only).
    pub every_chunks: Option<usize>,
    /// After this much time with at least one newly completed chunk.
    pub every: Duration,
}

/// [`LinSink`] plus the bookkeeping of completed chunks, writing checkpoints as it goes.
pub struct CheckpointingSink<'a> {
    inner: &'a mut LinSink,
    policy: Option<CheckpointPolicy>,
    state: LinCheckpoint,
    since_write: usize,
    last_write: Instant,
    started: Instant,
    writes: u64,
    error: Option<CheckpointError>,
    probe: Option<&'a LatencyProbe>,
}

/// Per-chunk state: the inner sink's accumulator and this chunk's sample counts.
pub struct Partial {
    acc: StepAccumulator,
    issued: Instant,
    accepted: u64,
    nonfinite: u64,
}

impl<'a> CheckpointingSink<'a> {
    /// Wraps `inner`, whose accumulators must already hold `state`'s (a resume) or nothing.
    pub fn new(inner: &'a mut LinSink, state: LinCheckpoint, policy: Option<CheckpointPolicy>) -> Self {
        CheckpointingSink { inner, policy, state, since_write: 0, last_write: Instant::now(), started: Instant::now(), writes: 0, error: None, probe: None }
    }

    /// Records batch ingest and chunk round-trip latencies into `probe`.
    pub fn with_probe(mut self, probe: Option<&'a LatencyProbe>) -> Self {
        self.probe = probe;
        self
    }

    /// Checkpoints written so far.
    pub fn writes(&self) -> u64 {
        self.writes
    }

    /// A write failure that stopped sampling (the run's error is this, not the sink's text).
    pub fn take_error(&mut self) -> Option<CheckpointError> {
        self.error.take()
    }

    /// The state as a checkpoint now (accumulators from the inner sink).
    pub fn snapshot(&self) -> LinCheckpoint {
        let mut ck = self.state.clone();
        ck.sampling_s += self.started.elapsed().as_secs_f64();
        ck.accumulators = self.inner.accumulators().into_iter().map(|((job, role), acc)| AccumulatorState { job, role: role.into(), acc: acc.clone() }).collect();
        ck.accumulators.sort_by_key(|a| (a.job, a.role));
        ck
    }

    /// Writes the checkpoint now (if a path is set).
    pub fn write(&mut self) -> Result<(), CheckpointError> {
        let Some(p) = &self.policy else {
            return Ok(());
        };
        let path = p.path.clone();
        self.snapshot().save(&path)?;
        self.writes += 1;
        self.since_write = 0;
        self.last_write = Instant::now();
        Ok(())
    }

    fn maybe_write(&mut self) -> Result<(), SinkError> {
        let Some(p) = &self.policy else {
            return Ok(());
        };
        let due = self.since_write > 0 && (p.every_chunks.is_some_and(|n| self.since_write >= n) || self.last_write.elapsed() >= p.every);
        if due {
            if let Err(e) = self.write() {
                let msg = e.to_string();
                self.error = Some(e);
                return Err(SinkError(msg));
            }
        }
        Ok(())
    }
}

impl ChunkSink for CheckpointingSink<'_> {
    type Partial = Partial;
    fn begin(&mut self, meta: &ChunkMeta) -> Partial {
        Partial { acc: self.inner.begin(meta), issued: Instant::now(), accepted: 0, nonfinite: 0 }
    }
    fn add(&mut self, part: &mut Partial, meta: &ChunkMeta, step_begin: usize, num_steps: usize, obs: &[f32]) -> Result<AddOutcome, SinkError> {
        let t = Instant::now();
        let out = self.inner.add(&mut part.acc, meta, step_begin, num_steps, obs)?;
        if let Some(p) = self.probe {
            p.ingest(t.elapsed());
        }
        let n = (num_steps * meta.worlds) as u64;
        match out {
            AddOutcome::Accepted => part.accepted += n,
            AddOutcome::NonFinite => part.nonfinite += n,
        }
        Ok(out)
    }
    fn commit(&mut self, part: Partial, meta: &ChunkMeta) -> Result<(), SinkError> {
        if let Some(p) = self.probe {
            p.chunk(part.issued.elapsed());
        }
        self.inner.commit(part.acc, meta)?;
        let acct = if meta.role == Role::Target { &mut self.state.target } else { &mut self.state.source };
        let samples = (meta.worlds * meta.horizon) as u64;
        acct.sent += samples;
        acct.received += part.accepted + part.nonfinite;
        acct.accumulated += part.accepted;
        acct.rejected.nonfinite += part.nonfinite;
        acct.rollouts += meta.worlds as u64;
        self.state.done.push(DoneChunk { job: meta.job, role: meta.role.into(), rollout_begin: meta.rollout_begin, worlds: meta.worlds as u32 });
        self.since_write += 1;
        self.maybe_write()
    }
    fn idle(&mut self) -> Result<(), SinkError> {
        self.inner.idle()?;
        self.maybe_write()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fp() -> RunFingerprint {
        RunFingerprint {
            method: "lin".into(),
            task: "t".into(),
            source: None,
            seed: 1,
            rollouts: 100,
            source_rollouts: 50,
            sequences: 2,
            horizon: 3,
            actions: "random".into(),
            backend: "cpu".into(),
            d_t: 2,
            d_s: 2,
            act_dim: 1,
        }
    }

    fn spec(job: usize, role: Role, b: u64, w: u32) -> ChunkSpec {
        ChunkSpec { job, role, rollout_begin: b, worlds: w }
    }

    #[test]
    fn remaining_subtracts_completed_ranges_whatever_the_chunking() {
        let plan = vec![spec(0, Role::Target, 0, 40), spec(0, Role::Target, 40, 40), spec(0, Role::Target, 80, 20), spec(1, Role::Source, 0, 50)];
        let done = vec![
            DoneChunk { job: 0, role: RoleName::Target, rollout_begin: 10, worlds: 15 },
            DoneChunk { job: 0, role: RoleName::Target, rollout_begin: 30, worlds: 20 },
            DoneChunk { job: 1, role: RoleName::Source, rollout_begin: 0, worlds: 50 },
        ];
        let rest = remaining_chunks(&plan, &done, &fp()).unwrap();
        assert_eq!(rest, vec![spec(0, Role::Target, 0, 10), spec(0, Role::Target, 25, 5), spec(0, Role::Target, 50, 30), spec(0, Role::Target, 80, 20)]);
        let covered: u64 = rest.iter().map(|c| c.worlds as u64).sum::<u64>() + done.iter().map(|d| d.worlds as u64).sum::<u64>();
        assert_eq!(covered, 150);
    }

    #[test]
    fn overlapping_completed_chunks_are_refused() {
        let done = vec![
            DoneChunk { job: 0, role: RoleName::Target, rollout_begin: 0, worlds: 10 },
            DoneChunk { job: 0, role: RoleName::Target, rollout_begin: 5, worlds: 10 },
        ];
        let e = remaining_chunks(&[spec(0, Role::Target, 0, 100)], &done, &fp()).unwrap_err();
        assert!(e.contains("overlap"), "{e}");
    }

    fn sample_checkpoint() -> LinCheckpoint {
        let f = fp();
        let mut accumulators = Vec::new();
        for job in 0..2 {
            for role in [RoleName::Target, RoleName::Source] {
                let mut acc = StepAccumulator::new(3, 2);
                if job == 0 && role == RoleName::Target {
                    acc.add_batch(0, 3, 4, &[0.25f32; 24]).unwrap();
                }
                accumulators.push(AccumulatorState { job, role, acc });
            }
        }
        let target = Accounting { sent: 12, received: 12, accumulated: 12, rollouts: 4, ..Accounting::default() };
        LinCheckpoint {
            fingerprint: f,
            sequences: vec![vec![0.5; 2], vec![-0.5; 2]],
            done: vec![DoneChunk { job: 0, role: RoleName::Target, rollout_begin: 0, worlds: 4 }],
            accumulators,
            target,
            source: Accounting::default(),
            sampling_s: 1.5,
            resumes: 0,
        }
    }

    #[test]
    fn save_load_round_trip_and_damage_is_detected() {
        let dir = std::env::temp_dir().join(format!("lumos-ck-test-{}", std::process::id()));
        let path = dir.join("c.ckpt");
        let ck = sample_checkpoint();
        ck.save(&path).unwrap();
        assert_eq!(LinCheckpoint::load(&path).unwrap(), ck);

        let bytes = fs::read(&path).unwrap();
        fs::write(&path, &bytes[..bytes.len() - 7]).unwrap();
        let e = LinCheckpoint::load(&path).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");

        let mut flipped = bytes.clone();
        let i = bytes.len() - 20;
        flipped[i] = if flipped[i] == b'1' { b'2' } else { b'1' };
        fs::write(&path, &flipped).unwrap();
        let e = LinCheckpoint::load(&path).unwrap_err().to_string();
        assert!(e.contains("checksum mismatch"), "{e}");

        fs::write(&path, b"{\"a\":1}").unwrap();
        assert!(LinCheckpoint::load(&path).unwrap_err().to_string().contains("no header line"));
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn accounting_that_disagrees_with_the_accumulators_is_corrupt() {
        let mut ck = sample_checkpoint();
        ck.target.accumulated = 11;
        assert!(ck.check().unwrap_err().contains("accumulators hold 12"));
    }

    #[test]
    fn mismatch_names_the_flag() {
        let a = fp();
        let mut b = fp();
        b.seed = 9;
        let (field, ck, run) = a.first_difference(&b).unwrap();
        assert_eq!((field, ck.as_str(), run.as_str()), ("--seed", "1", "9"));
    }
}

//! Parity with stable-baselines3 and load/act error handling, on the shipped
//! `models/swimmer/` policy.
//!
//! The parity test runs `sim_bridge/scripts/dump_policy_parity.py` with the venv's python
//! (`LUMOS_PYTHON`, default `<repo>/.venv/bin/python`), which writes raw observations and
//! SB3's `model.predict(vecnormalize.normalize_obs(obs), deterministic=True)` actions to a
//! JSON file in a temporary directory, and compares them with [`Policy::act_batch`] and
//! [`Policy::act`] to 1e-5.

use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;

use lumos_policy::{Policy, PolicyError, PolicyLoadError};

const TOL: f32 = 1e-5;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .unwrap()
}

fn swimmer_dir() -> PathBuf {
    repo_root().join("models/swimmer")
}

/// A fresh, empty temporary directory unique to this process and test, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> TempDir {
        let dir =
            std::env::temp_dir().join(format!("lumos-policy-test-{}-{name}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        TempDir(dir)
    }
}

impl std::ops::Deref for TempDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = fs::remove_dir_all(&self.0);
    }
}

/// Copies the three files the runtime reads from models/swimmer into a temp dir.
fn swimmer_copy(name: &str) -> TempDir {
    let dir = TempDir::new(name);
    for f in ["policy.pt", "obs_norm.json", "metadata.json"] {
        fs::copy(swimmer_dir().join(f), dir.join(f)).unwrap();
    }
    dir
}

fn load_err(dir: &Path) -> PolicyLoadError {
    match Policy::load(dir) {
        Ok(_) => panic!(
            "Policy::load({}) succeeded, expected an error",
            dir.display()
        ),
        Err(e) => e,
    }
}

fn python() -> PathBuf {
    std::env::var_os("LUMOS_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join(".venv/bin/python"))
}

struct Reference {
    obs_dim: usize,
    act_dim: usize,
    n: usize,
    obs: Vec<f32>,
    actions: Vec<f32>,
}

fn sb3_reference() -> Reference {
    let tmp = TempDir::new("parity");
    let out = tmp.join("parity.json");
    let py = python();
    let script = repo_root().join("sim_bridge/scripts/dump_policy_parity.py");
    let status = Command::new(&py)
        .arg(&script)
        .arg("--model-dir")
        .arg(swimmer_dir())
        .arg("--out")
        .arg(&out)
        .args(["--n", "64", "--seed", "0"])
        .status()
        .unwrap_or_else(|e| panic!("cannot run {} (set LUMOS_PYTHON): {e}", py.display()));
    assert!(
        status.success(),
        "{} {} failed: {status}",
        py.display(),
        script.display()
    );
    let v: serde_json::Value = serde_json::from_str(&fs::read_to_string(&out).unwrap()).unwrap();
    let flat = |key: &str| -> Vec<f32> {
        v[key]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|row| {
                row.as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap() as f32)
            })
            .collect()
    };
    Reference {
        obs_dim: v["obs_dim"].as_u64().unwrap() as usize,
        act_dim: v["act_dim"].as_u64().unwrap() as usize,
        n: v["n"].as_u64().unwrap() as usize,
        obs: flat("obs"),
        actions: flat("actions"),
    }
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn parity_with_sb3_predict_deterministic() {
    let r = sb3_reference();
    let policy = Policy::load(&swimmer_dir()).unwrap();
    assert_eq!((policy.obs_dim(), policy.act_dim()), (r.obs_dim, r.act_dim));
    assert_eq!(r.obs.len(), r.n * r.obs_dim);
    assert!(
        r.n >= 64 + 4,
        "expected random and extreme observations, got {}",
        r.n
    );
    // The reference exercises the action clipping.
    assert!(
        r.actions.iter().any(|&a| a == 1.0 || a == -1.0),
        "no clipped action in the reference"
    );

    let mut batched = vec![0f32; r.n * r.act_dim];
    policy.act_batch(&r.obs, r.n, &mut batched).unwrap();
    let d_batch = max_abs_diff(&batched, &r.actions);

    let mut single = vec![0f32; r.n * r.act_dim];
    for i in 0..r.n {
        policy
            .act(
                &r.obs[i * r.obs_dim..(i + 1) * r.obs_dim],
                &mut single[i * r.act_dim..(i + 1) * r.act_dim],
            )
            .unwrap();
    }
    let d_single = max_abs_diff(&single, &r.actions);
    eprintln!("parity over {} observations: max |rust - sb3| batched {d_batch:e}, one-by-one {d_single:e}", r.n);
    assert!(
        d_batch <= TOL,
        "batched max |rust - sb3| = {d_batch:e} > {TOL:e}"
    );
    assert!(
        d_single <= TOL,
        "one-by-one max |rust - sb3| = {d_single:e} > {TOL:e}"
    );
    // Every action is inside the bounds.
    for row in batched.chunks_exact(r.act_dim) {
        for (j, &x) in row.iter().enumerate() {
            assert!(
                x >= policy.action_low()[j] && x <= policy.action_high()[j],
                "{row:?}"
            );
        }
    }
}

#[test]
fn loads_swimmer_dims() {
    let p = Policy::load(&swimmer_dir()).unwrap();
    assert_eq!((p.obs_dim(), p.act_dim()), (8, 2));
    let mut a = [0f32; 2];
    p.act(&[0.0; 8], &mut a).unwrap();
    assert!(a.iter().all(|x| x.is_finite()));
    let mut none: [f32; 0] = [];
    p.act_batch(&[], 0, &mut none).unwrap();
}

#[test]
fn missing_dir_names_path() {
    let dir = std::env::temp_dir().join("lumos-policy-test-does-not-exist/swimmer");
    let e = load_err(&dir);
    assert!(matches!(e, PolicyLoadError::MissingDir { .. }), "{e:?}");
    let msg = e.to_string();
    assert!(msg.contains(&dir.display().to_string()), "{msg}");
    assert!(!msg.contains('\n'), "{msg}");
}

#[test]
fn missing_files_name_path() {
    for f in ["policy.pt", "obs_norm.json", "metadata.json"] {
        let dir = swimmer_copy(&format!("missing-{f}"));
        fs::remove_file(dir.join(f)).unwrap();
        let e = load_err(&dir);
        assert!(
            matches!(e, PolicyLoadError::MissingFile { .. }),
            "{f}: {e:?}"
        );
        let msg = e.to_string();
        assert!(msg.contains(&dir.join(f).display().to_string()), "{msg}");
        assert!(msg.contains("missing"), "{msg}");
    }
}

#[test]
fn corrupt_torchscript_is_an_error_not_a_panic() {
    let dir = swimmer_copy("corrupt-pt");
    let pt = dir.join("policy.pt");
    // Garbage.
    fs::write(&pt, b"this is not a TorchScript archive\x00\x01\x02").unwrap();
    let e = load_err(&dir);
    assert!(
        matches!(e, PolicyLoadError::CorruptTorchScript { .. }),
        "{e:?}"
    );
    let msg = e.to_string();
    assert!(
        msg.contains(&pt.display().to_string()) && !msg.contains('\n'),
        "{msg}"
    );
    eprintln!("garbage policy.pt: {msg}");
    // Truncated: the first half of the real archive.
    let bytes = fs::read(swimmer_dir().join("policy.pt")).unwrap();
    fs::write(&pt, &bytes[..bytes.len() / 2]).unwrap();
    let e = load_err(&dir);
    assert!(
        matches!(e, PolicyLoadError::CorruptTorchScript { .. }),
        "{e:?}"
    );
    eprintln!("truncated policy.pt: {e}");
    // Empty.
    fs::write(&pt, b"").unwrap();
    assert!(matches!(
        load_err(&dir),
        PolicyLoadError::CorruptTorchScript { .. }
    ));
}

#[test]
fn bad_obs_norm_names_path_and_field() {
    let dir = swimmer_copy("bad-obs-norm");
    let path = dir.join("obs_norm.json");
    let good = fs::read_to_string(&path).unwrap();

    // Truncated JSON.
    fs::write(&path, &good[..good.len() / 2]).unwrap();
    let e = load_err(&dir);
    assert!(matches!(e, PolicyLoadError::BadObsNorm { .. }), "{e:?}");
    let msg = e.to_string();
    assert!(
        msg.contains(&path.display().to_string()) && !msg.contains('\n'),
        "{msg}"
    );
    eprintln!("truncated obs_norm.json: {msg}");

    // A missing field is named.
    let mut v: serde_json::Value = serde_json::from_str(&good).unwrap();
    v.as_object_mut().unwrap().remove("var");
    fs::write(&path, v.to_string()).unwrap();
    let msg = load_err(&dir).to_string();
    assert!(
        msg.contains("`var`") && msg.contains(&path.display().to_string()),
        "{msg}"
    );

    // mean and var of different lengths.
    let mut v: serde_json::Value = serde_json::from_str(&good).unwrap();
    v["var"].as_array_mut().unwrap().pop();
    fs::write(&path, v.to_string()).unwrap();
    let msg = load_err(&dir).to_string();
    assert!(
        msg.contains("`var`") && msg.contains("7") && msg.contains("8"),
        "{msg}"
    );

    // A negative variance.
    let mut v: serde_json::Value = serde_json::from_str(&good).unwrap();
    v["var"][3] = serde_json::json!(-1.0);
    fs::write(&path, v.to_string()).unwrap();
    let msg = load_err(&dir).to_string();
    assert!(msg.contains("`var`[3]"), "{msg}");
}

#[test]
fn obs_norm_and_metadata_dimension_mismatch() {
    let dir = swimmer_copy("dim-mismatch");
    let path = dir.join("obs_norm.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(&path).unwrap()).unwrap();
    v["mean"].as_array_mut().unwrap().pop();
    v["var"].as_array_mut().unwrap().pop();
    fs::write(&path, v.to_string()).unwrap();
    let e = load_err(&dir);
    assert!(
        matches!(e, PolicyLoadError::DimensionMismatch { .. }),
        "{e:?}"
    );
    let msg = e.to_string();
    assert!(
        msg.contains("obs_dim") && msg.contains("expected 8, got 7"),
        "{msg}"
    );
    eprintln!("{msg}");

    // Action bounds of another length than the module's output.
    let dir = swimmer_copy("act-mismatch");
    let path = dir.join("metadata.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(&path).unwrap()).unwrap();
    v["action_low"] = serde_json::json!([-1.0, -1.0, -1.0]);
    v["action_high"] = serde_json::json!([1.0, 1.0, 1.0]);
    v.as_object_mut().unwrap().remove("action_dim");
    fs::write(&path, v.to_string()).unwrap();
    let e = load_err(&dir);
    assert!(
        matches!(e, PolicyLoadError::DimensionMismatch { .. }),
        "{e:?}"
    );
    eprintln!("{e}");
}

#[test]
fn wrong_lengths_are_policy_errors() {
    let p = Policy::load(&swimmer_dir()).unwrap();
    let mut out = [0f32; 2];
    let e = p.act(&[0.0; 7], &mut out).unwrap_err();
    assert!(
        matches!(
            e,
            PolicyError::ObsLength {
                expected: 8,
                got: 7,
                ..
            }
        ),
        "{e:?}"
    );
    assert!(
        e.to_string().contains("expected 8") && e.to_string().contains("got 7"),
        "{e}"
    );
    let mut out4 = [0f32; 4];
    let e = p.act_batch(&[0.0; 24], 2, &mut out4).unwrap_err();
    assert!(
        matches!(
            e,
            PolicyError::ObsLength {
                expected: 16,
                got: 24,
                n: 2,
                ..
            }
        ),
        "{e:?}"
    );
    let e = p.act(&[0.0; 8], &mut out4).unwrap_err();
    assert!(
        matches!(
            e,
            PolicyError::OutLength {
                expected: 2,
                got: 4,
                ..
            }
        ),
        "{e:?}"
    );
}

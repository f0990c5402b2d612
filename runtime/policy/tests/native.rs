//! The native MLP path against tch on the shipped policies, its zero-allocation step, and
//! its errors for corrupt, unsupported or mismatched models.
//!
//! Models made for the error tests are written by real torch (the venv's python,
//! `LUMOS_PYTHON`, default `<repo>/.venv/bin/python`) or by rewriting entries of a shipped
//! `policy.pt` with the zip crate.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::fs;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::Command;

use lumos_policy::lumos_kernels::Isa;
use lumos_policy::{
    NativeLoadError, NativeMlp, NativePolicy, Policy, PolicyError, PolicyLoadError,
};

const TOL: f32 = 1e-5;

// ---- allocation counter (per thread, so that parallel tests do not disturb it) ----------
struct Counting;

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

fn count() {
    let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        count();
        System.alloc(l)
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        count();
        System.alloc_zeroed(l)
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        count();
        System.realloc(p, l, n)
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        System.dealloc(p, l)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocs() -> u64 {
    ALLOCS.with(|c| c.get())
}

// ---- helpers ----------------------------------------------------------------------------
fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .unwrap()
}

fn model(task: &str) -> PathBuf {
    repo_root().join("models").join(task)
}

/// A fresh temporary directory, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> TempDir {
        let dir =
            std::env::temp_dir().join(format!("lumos-native-test-{}-{name}", std::process::id()));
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

fn copy_model(task: &str, name: &str) -> TempDir {
    let dir = TempDir::new(name);
    for f in ["policy.pt", "obs_norm.json", "metadata.json"] {
        fs::copy(model(task).join(f), dir.join(f)).unwrap();
    }
    dir
}

/// splitmix64 uniform in [-1, 1).
struct Rng(u64);

impl Rng {
    fn unif(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }
}

/// Raw observations: most within 4 std of the training statistics, one in eight far
/// outside (normalised values clipped), plus the mean itself and all zeros.
fn observations(p: &Policy, n: usize, seed: u64) -> Vec<f32> {
    let (d, norm) = (p.obs_dim(), obs_norm(p.dir()));
    let mut r = Rng(seed);
    let mut out = Vec::with_capacity(n * d);
    for k in 0..n {
        for j in 0..d {
            let (m, s) = (norm.0[j], (norm.1[j] + 1e-8).sqrt());
            let v = match k {
                0 => m,
                1 => 0.0,
                _ if k % 8 == 7 => m + 40.0 * s * r.unif(),
                _ => m + 4.0 * s * r.unif(),
            };
            out.push(v as f32);
        }
    }
    out
}

fn obs_norm(dir: &Path) -> (Vec<f64>, Vec<f64>) {
    let v: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(dir.join("obs_norm.json")).unwrap()).unwrap();
    let f = |k: &str| {
        v[k].as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    (f("mean"), f("var"))
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn python() -> PathBuf {
    std::env::var_os("LUMOS_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join(".venv/bin/python"))
}

/// Writes `dir/policy.pt`: torch `nn.Sequential(<layers>)` for an input of `obs_dim`, traced
/// (and frozen unless `freeze` is false), as train_ppo.py exports.
fn torch_model(dir: &Path, layers: &str, obs_dim: usize, freeze: bool) {
    let script = format!(
        "import torch, torch.nn as nn\n\
         torch.manual_seed(0)\n\
         m = nn.Sequential({layers}).eval()\n\
         with torch.no_grad():\n    t = torch.jit.trace(m, torch.zeros(1, {obs_dim}))\n\
         t = torch.jit.freeze(t.eval()) if {freeze} else t\n\
         t.save(r'{}')\n",
        dir.join("policy.pt").display(),
        freeze = if freeze { "True" } else { "False" },
    );
    let st = Command::new(python())
        .args(["-c", &script])
        .status()
        .unwrap();
    assert!(st.success(), "torch model export failed");
}

/// Rewrites the zip archive `pt`: each entry passed through `edit(name, bytes)`, dropped
/// when it returns None.
fn rewrite_archive(pt: &Path, mut edit: impl FnMut(&str, Vec<u8>) -> Option<Vec<u8>>) {
    let mut src = zip::ZipArchive::new(fs::File::open(pt).unwrap()).unwrap();
    let mut entries = Vec::new();
    for i in 0..src.len() {
        let mut f = src.by_index(i).unwrap();
        let mut b = Vec::new();
        f.read_to_end(&mut b).unwrap();
        entries.push((f.name().to_string(), b));
    }
    let mut w = zip::ZipWriter::new(fs::File::create(pt).unwrap());
    for (name, b) in entries {
        if let Some(b) = edit(&name, b) {
            w.start_file(
                name,
                zip::write::FileOptions::default()
                    .compression_method(zip::CompressionMethod::Stored),
            )
            .unwrap();
            w.write_all(&b).unwrap();
        }
    }
    w.finish().unwrap();
}

// ---- parity -------------------------------------------------------------------------------
#[test]
fn native_equals_tch_on_every_shipped_policy() {
    tch::set_num_threads(1);
    let required = ["swimmer", "halfcheetah", "invertedpendulum-masked"];
    let later = ["walker2d", "ant"];
    let mut checked = 0;
    for task in required.iter().chain(&later) {
        if !model(task).join("policy.pt").exists() {
            assert!(
                !required.contains(task),
                "models/{task}/policy.pt is shipped and missing"
            );
            eprintln!("{task}: not trained yet, skipped");
            continue;
        }
        let tch_policy = Policy::load(&model(task)).unwrap();
        let n = 2000;
        let obs = observations(&tch_policy, n, 17);
        let (d, a) = (tch_policy.obs_dim(), tch_policy.act_dim());
        let mut want = vec![0f32; n * a];
        for k in 0..n {
            tch_policy
                .act(&obs[k * d..(k + 1) * d], &mut want[k * a..(k + 1) * a])
                .unwrap();
        }
        assert!(
            want.iter()
                .any(|&x| x == tch_policy.action_low()[0] || x == tch_policy.action_high()[0])
                || a == 1,
            "{task}: no clipped action among the references"
        );
        for isa in Isa::available() {
            let mut native = tch_policy.native().unwrap().with_isa(isa).unwrap();
            let mut single = vec![0f32; n * a];
            for k in 0..n {
                native
                    .act(&obs[k * d..(k + 1) * d], &mut single[k * a..(k + 1) * a])
                    .unwrap();
            }
            let mut batched = vec![0f32; n * a];
            native.act_batch(&obs, n, &mut batched).unwrap();
            let (ds, db) = (max_abs_diff(&single, &want), max_abs_diff(&batched, &want));
            eprintln!(
                "{task} {} [{isa:?}]: max |native - tch| over {n} observations: act {ds:e}, act_batch {db:e}",
                native.mlp().describe()
            );
            assert!(
                ds <= TOL && db <= TOL,
                "{task} {isa:?}: {ds:e} / {db:e} > {TOL:e}"
            );
            assert_eq!(single, batched, "{task} {isa:?}: act and act_batch differ");
        }
        checked += 1;
    }
    assert!(checked >= required.len());
}

#[test]
fn shipped_architectures_are_read() {
    let arch = |t: &str| {
        NativeMlp::from_torchscript(&model(t).join("policy.pt"))
            .unwrap()
            .describe()
    };
    // train_ppo.py: HalfCheetah has the zoo's ReLU 256x256, the others SB3's Tanh 64x64.
    assert_eq!(arch("halfcheetah"), "17 -> 256 relu -> 256 relu -> 6");
    assert_eq!(arch("swimmer"), "8 -> 64 tanh -> 64 tanh -> 2");
    assert_eq!(
        arch("invertedpendulum-masked"),
        "2 -> 64 tanh -> 64 tanh -> 1"
    );
}

#[test]
fn nan_observation_gives_nan_actions_as_tch() {
    let p = Policy::load(&model("halfcheetah")).unwrap();
    let mut native = p.native().unwrap();
    let mut obs = observations(&p, 1, 3);
    obs[4] = f32::NAN;
    let (mut a, mut b) = ([0f32; 6], [0f32; 6]);
    p.act(&obs, &mut a).unwrap();
    native.act(&obs, &mut b).unwrap();
    assert!(a.iter().all(|x| x.is_nan()), "tch: {a:?}");
    assert!(b.iter().all(|x| x.is_nan()), "native: {b:?}");
}

#[test]
fn a_step_allocates_nothing() {
    let mut native = NativePolicy::load(&model("halfcheetah")).unwrap();
    let p = Policy::load(&model("halfcheetah")).unwrap();
    let obs = observations(&p, 16, 5);
    let mut out = vec![0f32; 16 * 6];
    native.act(&obs[..17], &mut out[..6]).unwrap();
    let before = allocs();
    for k in 0..1000 {
        let o = &obs[(k % 16) * 17..(k % 16 + 1) * 17];
        native.act(o, &mut out[..6]).unwrap();
    }
    native.act_batch(&obs, 16, &mut out).unwrap();
    let during = allocs() - before;
    assert_eq!(during, 0, "{during} allocations in 1000 act + 1 act_batch");
    // The counter works: a Vec is one allocation.
    let v = vec![1u8; 10];
    assert_eq!(allocs() - before, 1);
    drop(v);
}

#[test]
fn wrong_lengths_are_policy_errors() {
    let mut n = NativePolicy::load(&model("swimmer")).unwrap();
    let e = n.act(&[0.0; 7], &mut [0.0; 2]).unwrap_err();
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
    let e = n.act_batch(&[0.0; 16], 2, &mut [0.0; 2]).unwrap_err();
    assert!(
        matches!(
            e,
            PolicyError::OutLength {
                expected: 4,
                got: 2,
                ..
            }
        ),
        "{e:?}"
    );
    n.act_batch(&[], 0, &mut []).unwrap();
}

// ---- a real torch MLP of another shape is read as well ----------------------------------
#[test]
fn mixed_activations_odd_widths_and_no_bias() {
    let dir = copy_model("swimmer", "mixed");
    torch_model(
        &dir,
        "nn.Linear(8, 33), nn.Tanh(), nn.Linear(33, 5, bias=False), nn.ReLU(), nn.Linear(5, 2), nn.Tanh()",
        8,
        true,
    );
    let p = Policy::load(&dir).unwrap();
    let mut native = NativePolicy::from_policy(&p).unwrap();
    assert_eq!(native.mlp().describe(), "8 -> 33 tanh -> 5 relu -> 2 tanh");
    let n = 500;
    let obs = observations(&p, n, 9);
    let (mut want, mut got) = (vec![0f32; n * 2], vec![0f32; n * 2]);
    p.act_batch(&obs, n, &mut want).unwrap();
    native.act_batch(&obs, n, &mut got).unwrap();
    let d = max_abs_diff(&got, &want);
    assert!(d <= TOL, "{d:e}");
}

// ---- errors -------------------------------------------------------------------------------
fn native_err(dir: &Path) -> NativeLoadError {
    match NativePolicy::load(dir) {
        Ok(_) => panic!(
            "NativePolicy::load({}) succeeded, expected an error",
            dir.display()
        ),
        Err(e) => e,
    }
}

fn one_line_naming(e: &NativeLoadError, path: &Path) -> String {
    let msg = e.to_string();
    assert!(msg.contains(&path.display().to_string()), "{msg}");
    assert!(!msg.contains('\n'), "{msg}");
    msg
}

#[test]
fn missing_dir_and_files() {
    let dir = std::env::temp_dir().join("lumos-native-test-does-not-exist/halfcheetah");
    let e = native_err(&dir);
    assert!(
        matches!(
            e,
            NativeLoadError::Policy(PolicyLoadError::MissingDir { .. })
        ),
        "{e:?}"
    );
    one_line_naming(&e, &dir);
    let dir = copy_model("swimmer", "missing-pt");
    fs::remove_file(dir.join("policy.pt")).unwrap();
    let e = native_err(&dir);
    assert!(
        matches!(
            e,
            NativeLoadError::Policy(PolicyLoadError::MissingFile { .. })
        ),
        "{e:?}"
    );
    one_line_naming(&e, &dir.join("policy.pt"));
    let e = NativeMlp::from_torchscript(&dir.join("policy.pt")).unwrap_err();
    assert!(
        matches!(
            e,
            NativeLoadError::Policy(PolicyLoadError::MissingFile { .. })
        ),
        "{e:?}"
    );
}

#[test]
fn corrupt_archives_are_errors_not_panics() {
    let dir = copy_model("swimmer", "corrupt");
    let pt = dir.join("policy.pt");
    let good = fs::read(&pt).unwrap();
    for (what, bytes) in [
        ("garbage", b"not a zip archive at all\x00\x01".to_vec()),
        ("empty", Vec::new()),
        ("truncated", good[..good.len() / 2].to_vec()),
        ("tail cut", good[..good.len() - 30].to_vec()),
    ] {
        fs::write(&pt, &bytes).unwrap();
        let e = NativeMlp::from_torchscript(&pt).unwrap_err();
        assert!(
            matches!(e, NativeLoadError::Archive { .. }),
            "{what}: {e:?}"
        );
        eprintln!("{what}: {}", one_line_naming(&e, &pt));
        // Through the policy loader tch refuses it first, with its own error.
        let e = native_err(&dir);
        assert!(
            matches!(
                e,
                NativeLoadError::Policy(PolicyLoadError::CorruptTorchScript { .. })
            ),
            "{what}: {e:?}"
        );
    }
}

#[test]
fn damaged_entries_name_what_is_wrong() {
    let dir = copy_model("swimmer", "damaged");
    let pt = dir.join("policy.pt");
    let good = fs::read(model("swimmer").join("policy.pt")).unwrap();
    let reset = || fs::write(&pt, &good).unwrap();

    // No constants.pkl.
    reset();
    rewrite_archive(&pt, |n, b| (!n.ends_with("/constants.pkl")).then_some(b));
    let e = NativeMlp::from_torchscript(&pt).unwrap_err();
    let msg = one_line_naming(&e, &pt);
    assert!(
        matches!(e, NativeLoadError::Archive { .. }) && msg.contains("constants.pkl is missing"),
        "{msg}"
    );

    // A storage cut short.
    reset();
    rewrite_archive(&pt, |n, mut b| {
        if n.ends_with("/constants/2") {
            b.truncate(b.len() - 4);
        }
        Some(b)
    });
    let e = NativeMlp::from_torchscript(&pt).unwrap_err();
    let msg = one_line_naming(&e, &pt);
    assert!(
        matches!(e, NativeLoadError::BadConstants { .. }) && msg.contains("CONSTANTS.c2"),
        "{msg}"
    );
    eprintln!("{msg}");

    // constants.pkl truncated.
    reset();
    rewrite_archive(&pt, |n, mut b| {
        if n.ends_with("/constants.pkl") {
            b.truncate(b.len() / 2);
        }
        Some(b)
    });
    let e = NativeMlp::from_torchscript(&pt).unwrap_err();
    let msg = one_line_naming(&e, &pt);
    assert!(
        matches!(e, NativeLoadError::BadConstants { .. }) && msg.contains("truncated"),
        "{msg}"
    );

    // float64 weights.
    reset();
    rewrite_archive(&pt, |n, b| {
        if n.ends_with("/constants.pkl") {
            let s = b.windows(12).position(|w| w == b"FloatStorage").unwrap();
            let mut b = b;
            b.splice(s..s + 12, b"DoubleStorag".iter().copied());
            return Some(b);
        }
        Some(b)
    });
    let e = NativeMlp::from_torchscript(&pt).unwrap_err();
    let msg = one_line_naming(&e, &pt);
    assert!(
        msg.contains("DoubleStorag") && msg.contains("only float32"),
        "{msg}"
    );

    // Another operation in the code.
    reset();
    rewrite_archive(&pt, |n, b| {
        if n.ends_with(".py") {
            return Some(
                String::from_utf8(b)
                    .unwrap()
                    .replacen("torch.tanh", "torch.sigmoid", 1)
                    .into_bytes(),
            );
        }
        Some(b)
    });
    let e = NativeMlp::from_torchscript(&pt).unwrap_err();
    let msg = one_line_naming(&e, &pt);
    assert!(
        matches!(e, NativeLoadError::UnsupportedArchitecture { .. })
            && msg.contains("calls torch.sigmoid"),
        "{msg}"
    );
    eprintln!("{msg}");
}

#[test]
fn unsupported_torch_models_are_refused_with_what_was_found() {
    // A layer norm between the linears.
    let dir = copy_model("swimmer", "layernorm");
    torch_model(
        &dir,
        "nn.Linear(8, 16), nn.LayerNorm(16), nn.Linear(16, 2)",
        8,
        true,
    );
    let e = native_err(&dir);
    let msg = one_line_naming(&e, &dir.join("policy.pt"));
    assert!(
        matches!(e, NativeLoadError::UnsupportedArchitecture { .. })
            && msg.contains("calls torch.layer_norm"),
        "{msg}"
    );
    eprintln!("{msg}");
    // The tch path still serves it.
    Policy::load(&dir).unwrap();

    // Traced but not frozen: the weights are module attributes.
    let dir = copy_model("swimmer", "unfrozen");
    torch_model(
        &dir,
        "nn.Linear(8, 16), nn.ReLU(), nn.Linear(16, 2)",
        8,
        false,
    );
    let e = native_err(&dir);
    let msg = one_line_naming(&e, &dir.join("policy.pt"));
    assert!(msg.contains("unfrozen module"), "{msg}");
    eprintln!("{msg}");
}

#[test]
fn weights_of_another_model_are_caught_by_the_load_check() {
    let swimmer = Policy::load(&model("swimmer")).unwrap();
    // Same dimensions, other weights: a mixed-up file.
    let dir = copy_model("swimmer", "other-weights");
    torch_model(
        &dir,
        "nn.Linear(8, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 2)",
        8,
        true,
    );
    let other = NativeMlp::from_torchscript(&dir.join("policy.pt")).unwrap();
    let e = NativePolicy::with_mlp(&swimmer, other).unwrap_err();
    assert!(matches!(e, NativeLoadError::Mismatch { .. }), "{e:?}");
    eprintln!(
        "{}",
        one_line_naming(&e, &model("swimmer").join("policy.pt"))
    );

    // Other dimensions.
    let cheetah = NativeMlp::from_torchscript(&model("halfcheetah").join("policy.pt")).unwrap();
    let e = NativePolicy::with_mlp(&swimmer, cheetah).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("17 -> 256 relu -> 256 relu -> 6 does not map obs_dim 8 to act_dim 2"),
        "{msg}"
    );
}

// ---- informative per-call timing ----------------------------------------------------------
fn thread_cpu_ns() -> u128 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid out-pointer for clock_gettime.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as u128 * 1_000_000_000 + ts.tv_nsec as u128
}

fn pct(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// Per-call wall-clock percentiles of `act` (tch and native, interleaved in blocks so
/// that both see the same machine load) and on-CPU time per call (thread CPU clock: what
/// the call costs with the other processes of a loaded machine taken out).
/// `cargo test --release -p lumos-policy --test native -- --ignored --nocapture per_call`
#[test]
#[ignore = "informative timing; run with --ignored --nocapture"]
fn per_call_latency() {
    tch::set_num_threads(1);
    let p = Policy::load(&model("halfcheetah")).unwrap();
    let mut native = p.native().unwrap();
    let obs = observations(&p, 64, 21);
    let d = p.obs_dim();
    let mut out = [0f32; 6];
    let (blocks, per_block) = (20, 1000);
    let mut wall: [Vec<f64>; 2] = [Vec::new(), Vec::new()];
    let mut cpu = [0u128; 2];
    for k in 0..200 {
        p.act(&obs[(k % 64) * d..(k % 64 + 1) * d], &mut out)
            .unwrap();
        native
            .act(&obs[(k % 64) * d..(k % 64 + 1) * d], &mut out)
            .unwrap();
    }
    for _ in 0..blocks {
        for (which, times) in wall.iter_mut().enumerate() {
            let c0 = thread_cpu_ns();
            for k in 0..per_block {
                let o = &obs[(k % 64) * d..(k % 64 + 1) * d];
                let t = std::time::Instant::now();
                if which == 0 {
                    p.act(o, &mut out).unwrap();
                } else {
                    native.act(o, &mut out).unwrap();
                }
                times.push(t.elapsed().as_secs_f64() * 1e6);
            }
            cpu[which] += thread_cpu_ns() - c0;
        }
    }
    let n = (blocks * per_block) as f64;
    let mut rows = Vec::new();
    for (which, name) in ["tch CModule", "native"].iter().enumerate() {
        let t = &mut wall[which];
        t.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let (p50, p99, p999) = (pct(t, 0.5), pct(t, 0.99), pct(t, 0.999));
        let c = cpu[which] as f64 / n / 1e3;
        eprintln!(
            "halfcheetah act, {name} [{:?}]: wall p50 {p50:.2} us, p99 {p99:.2} us, p99.9 {p999:.2} us; on-CPU {c:.2} us/call ({n} calls)",
            if which == 0 { None } else { Some(native.isa()) }
        );
        rows.push((p50, c));
    }
    eprintln!(
        "ratio tch/native: wall p50 {:.1}x, on-CPU {:.1}x",
        rows[0].0 / rows[1].0,
        rows[0].1 / rows[1].1
    );
}

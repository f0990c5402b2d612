//! The payload contract across the language boundary: Rust sends one job to a real Python
//! process over real iceoryx2 shared memory, the Python side answers with one batch derived
//! field by field from it (see `sim_bridge/lumos_bridge/wire_probe.py`), and every header
//! field and payload element is checked here.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use lumos_service::project::Project;
use lumos_service::transport::Transport;
use lumos_wire::{task_hash, BatchKind, JobHeader, JobKind, Role, ServiceNames, MAGIC, WIRE_VERSION};

#[test]
fn python_and_rust_agree_on_every_field() {
    let project = Project::discover(None).expect("project");
    let run_id = format!("xlang{}", std::process::id());
    let transport = Transport::create(ServiceNames::new(run_id.clone()), 1).expect("transport");
    let mut child = Command::new(&project.python)
        .args(["-m", "lumos_bridge.wire_probe", &run_id, "0"])
        .env("PYTHONPATH", project.python_path())
        .stdout(Stdio::null())
        .spawn()
        .expect("spawn python probe");

    let wait = |what: &str| {
        let t = Instant::now();
        loop {
            if let Some(s) = transport.receive().expect("receive") {
                return s;
            }
            assert!(t.elapsed() < Duration::from_secs(60), "no {what} from the Python probe");
            std::thread::sleep(Duration::from_millis(1));
        }
    };
    let hello = wait("hello");
    assert_eq!(hello.user_header().kind, BatchKind::Hello as u32);
    drop(hello);

    let payload: Vec<f32> = (0..3 * 7).map(|i| i as f32 * 0.25 - 2.0).collect();
    let job = JobHeader {
        magic: MAGIC,
        version: WIRE_VERSION,
        task_hash: task_hash("rotated-halfcheetah"),
        job_id: 0x0102_0304_0506_0708,
        chunk_id: u64::MAX - 5,
        rollout_begin: 4_000_000_001,
        seed: 0xDEAD_BEEF_CAFE,
        kind: JobKind::OpenLoop as u32,
        role: Role::Target as u32,
        num_worlds: 3,
        horizon: 17,
        act_dim: 6,
        sim_id: 0,
    };
    transport.send_job(0, job, &payload).expect("send job");
    let batch = wait("batch");
    let h = *batch.user_header();
    assert_eq!(h.magic, MAGIC);
    assert_eq!(h.version, WIRE_VERSION);
    assert_eq!(h.task_hash, task_hash("rotated-halfcheetah"), "task hash (also checks FNV-1a agrees)");
    assert_eq!(h.seq, job.seed);
    assert_eq!(h.job_id, job.job_id);
    assert_eq!(h.chunk_id, job.chunk_id);
    assert_eq!(h.rollout_begin, job.rollout_begin);
    assert_eq!(h.kind, BatchKind::Obs as u32);
    assert_eq!(h.role, Role::Target as u32);
    assert_eq!(h.sim_id, 0);
    assert_eq!(h.step_begin, 17);
    assert_eq!(h.num_steps, 1);
    assert_eq!(h.num_worlds, 3);
    assert_eq!(h.obs_dim, 7);
    assert_eq!(h.act_dim, 6);
    assert_eq!(h.source_obs_dim, JobKind::OpenLoop as u32);
    assert_eq!(h.pid, child.id());
    assert_eq!(batch.payload().len(), h.expected_len());
    for (i, (got, sent)) in batch.payload().iter().zip(&payload).enumerate() {
        assert_eq!(*got, 2.0 * sent + 1.0, "element {i}");
    }
    drop(batch);
    assert!(child.wait().expect("probe exit").success());
}

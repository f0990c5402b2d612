//! `lumos bench ingest`: the runtime's ingest path alone, fed by a Rust synthetic publisher.
//!
//! Three numbers on the same batch shape (default: one HalfCheetah chunk slice, 18 steps ×
//! 256 worlds × 17 floats, 313 KB), all in one run:
//! - `memcpy`: a plain copy of each batch's bytes from a ring of source buffers into one
//!   destination, the ceiling of anything that reads every byte once;
//! - `accumulate`: `StepAccumulator::add_batch` on the same ring, in process (no transport);
//! - `iceoryx2 + accumulate`: a publisher thread (its own iceoryx2 node, as a simulator is)
//!   loans a sample, writes the batch and its `BatchHeader`, sends with `RetryUntilDelivered`;
//!   the main thread receives it and accumulates it from shared memory, as the calibration
//!   loop does. No Python, so this is what the runtime can ingest, not what a simulator makes.
//!
//! The ring (8 buffers, the subscriber's buffer depth) keeps the copies from running out of
//! one cache-resident buffer, which would flatter `memcpy` and `accumulate` alike.

use std::time::Instant;

use anyhow::{anyhow, Context};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use lumos_stats::{BatchOutcome, StepAccumulator};
use lumos_wire::{BatchHeader, MAGIC, WIRE_VERSION};

const RING: usize = 8;

/// Flags of `lumos bench ingest`.
#[derive(Debug, clap::Args)]
pub struct IngestArgs {
    /// Observation dimension.
    #[arg(long, default_value_t = 17)]
    pub dim: usize,
    /// Steps per batch.
    #[arg(long, default_value_t = 18)]
    pub steps: usize,
    /// Worlds per batch.
    #[arg(long, default_value_t = 256)]
    pub worlds: usize,
    /// Batches per measurement.
    #[arg(long, default_value_t = 2000)]
    pub batches: usize,
    /// Repeats (medians are reported).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn ring(n: usize) -> Vec<Vec<f32>> {
    // Finite, varied values (the accumulator rejects non-finite batches).
    (0..RING).map(|r| (0..n).map(|i| ((i * 31 + r * 7) % 1000) as f32 * 1e-3 - 0.5).collect()).collect()
}

fn time_memcpy(src: &[Vec<f32>], batches: usize) -> f64 {
    let mut dst = vec![0f32; src[0].len()];
    let t0 = Instant::now();
    for b in 0..batches {
        dst.copy_from_slice(&src[b % RING]);
        std::hint::black_box(&mut dst);
    }
    t0.elapsed().as_secs_f64()
}

fn time_accumulate(a: &IngestArgs, src: &[Vec<f32>]) -> anyhow::Result<f64> {
    let mut acc = StepAccumulator::new(a.steps, a.dim);
    let t0 = Instant::now();
    for b in 0..a.batches {
        check(acc.add_batch(0, a.steps, a.worlds, &src[b % RING]).map_err(|e| anyhow!("{e}"))?)?;
    }
    std::hint::black_box(&acc);
    Ok(t0.elapsed().as_secs_f64())
}

fn check(o: BatchOutcome) -> anyhow::Result<()> {
    match o {
        BatchOutcome::Accepted { .. } => Ok(()),
        other => Err(anyhow!("synthetic batch not accepted: {other:?}")),
    }
}

/// Publisher thread → iceoryx2 → this thread's accumulator. Timed from the first batch
/// received to the last, so node and service set-up are not counted (`batches - 1` batches).
fn time_transport(a: &IngestArgs, src: &[Vec<f32>], rep: usize) -> anyhow::Result<f64> {
    let n = a.steps * a.worlds * a.dim;
    let name = format!("lumos/bench-ingest/{}/{rep}", std::process::id());
    let sn: ServiceName = name.as_str().try_into().map_err(|e| anyhow!("service name {name}: {e:?}"))?;
    let node = NodeBuilder::new().create::<ipc::Service>().map_err(|e| anyhow!("iceoryx2 node: {e:?}"))?;
    let service = node
        .service_builder(&sn)
        .publish_subscribe::<[f32]>()
        .user_header::<BatchHeader>()
        .max_publishers(1)
        .max_subscribers(1)
        .subscriber_max_buffer_size(RING)
        .history_size(0)
        .enable_safe_overflow(false)
        .create()
        .map_err(|e| anyhow!("iceoryx2 service {name}: {e:?}"))?;
    let sub = service.subscriber_builder().buffer_size(RING).create().map_err(|e| anyhow!("subscriber: {e:?}"))?;
    let (steps, worlds, dim, batches) = (a.steps as u32, a.worlds as u32, a.dim as u32, a.batches);
    let src_owned: Vec<Vec<f32>> = src.to_vec();
    // Handshake: a sample sent before the subscriber has connected to this publisher waits
    // in the connection's buffer, and once that is full iceoryx2 skips the subscriber
    // (NoConnectedReceiverAndBufferIsFull) instead of retrying: batches would be lost.
    // So the publisher announces itself, the subscriber connects, and only then it sends.
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<()>();
    let (go_tx, go_rx) = std::sync::mpsc::channel::<()>();
    let publisher = std::thread::spawn(move || -> anyhow::Result<()> {
        // its own node, as a simulator process has
        let node = NodeBuilder::new().create::<ipc::Service>().map_err(|e| anyhow!("publisher node: {e:?}"))?;
        let svc = node
            .service_builder(&sn)
            .publish_subscribe::<[f32]>()
            .user_header::<BatchHeader>()
            .open()
            .map_err(|e| anyhow!("open service: {e:?}"))?;
        let publisher = svc
            .publisher_builder()
            .initial_max_slice_len(n)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(|e| anyhow!("publisher: {e:?}"))?;
        let _ = ready_tx.send(());
        go_rx.recv().map_err(|_| anyhow!("the subscriber side went away before the start"))?;
        publisher.update_connections().map_err(|e| anyhow!("publisher connections: {e:?}"))?;
        for b in 0..batches {
            let mut s = publisher.loan_slice_uninit(n).map_err(|e| anyhow!("loan: {e:?}"))?;
            *s.user_header_mut() = BatchHeader {
                magic: MAGIC,
                version: WIRE_VERSION,
                seq: b as u64,
                num_steps: steps,
                num_worlds: worlds,
                obs_dim: dim,
                ..Default::default()
            };
            s.write_from_slice(&src_owned[b % RING]).send().map_err(|e| anyhow!("send: {e:?}"))?;
        }
        Ok(())
    });
    if ready_rx.recv().is_err() {
        return match publisher.join() {
            Ok(Err(e)) => Err(e.context("synthetic publisher failed")),
            _ => Err(anyhow!("synthetic publisher ended before it was ready")),
        };
    }
    sub.update_connections().map_err(|e| anyhow!("subscriber connections: {e:?}"))?;
    go_tx.send(()).map_err(|_| anyhow!("synthetic publisher ended before the start"))?;
    let mut acc = StepAccumulator::new(a.steps, a.dim);
    let mut got = 0usize;
    let mut t0 = None;
    while got < a.batches {
        match sub.receive().map_err(|e| anyhow!("receive: {e:?}"))? {
            Some(s) => {
                let h = *s.user_header();
                if h.seq != got as u64 {
                    anyhow::bail!("batch {} arrived as number {got}", h.seq);
                }
                check(acc.add_batch(h.step_begin as usize, h.num_steps as usize, h.num_worlds as usize, s.payload()).map_err(|e| anyhow!("{e}"))?)?;
                got += 1;
                t0.get_or_insert_with(Instant::now);
            }
            None => {
                if publisher.is_finished() && got < a.batches {
                    // the thread ended early: surface its error
                    if let Ok(Err(e)) = publisher.join() {
                        return Err(e.context("synthetic publisher failed"));
                    }
                    anyhow::bail!("synthetic publisher stopped after {got} of {} batches", a.batches);
                }
                std::hint::spin_loop();
            }
        }
    }
    let dt = t0.map(|t| t.elapsed().as_secs_f64()).unwrap_or(0.0);
    publisher.join().map_err(|_| anyhow!("synthetic publisher panicked"))??;
    std::hint::black_box(&acc);
    // scale to a.batches so all rows compare the same bytes
    Ok(dt * a.batches as f64 / (a.batches - 1) as f64)
}

/// Runs `lumos bench ingest`.
pub fn run(a: IngestArgs) -> anyhow::Result<()> {
    if a.dim == 0 || a.steps == 0 || a.worlds == 0 || a.batches < 2 || a.repeats == 0 {
        anyhow::bail!("--dim, --steps, --worlds and --repeats must be at least 1, --batches at least 2");
    }
    if a.steps * a.worlds * a.dim > lumos_wire::MAX_BATCH_ELEMS {
        anyhow::bail!("a batch of {} floats exceeds the wire's MAX_BATCH_ELEMS {}", a.steps * a.worlds * a.dim, lumos_wire::MAX_BATCH_ELEMS);
    }
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let n = a.steps * a.worlds * a.dim;
    let src = ring(n);
    let bytes = (n * 4 * a.batches) as f64;
    let (mut m, mut c, mut t) = (Vec::new(), Vec::new(), Vec::new());
    for rep in 0..a.repeats {
        m.push(time_memcpy(&src, a.batches));
        c.push(time_accumulate(&a, &src)?);
        t.push(time_transport(&a, &src, rep).context("iceoryx2 ingest")?);
    }
    let gbs = |s: f64| bytes / s / 1e9;
    let (gm, gc, gt) = (gbs(median(m)), gbs(median(c)), gbs(median(t)));
    let rows = serde_json::json!([
        {"what": "memcpy (same bytes, ring of 8 buffers)", "gb_per_s": gm, "fraction_of_memcpy": 1.0},
        {"what": "StepAccumulator::add_batch, in process", "gb_per_s": gc, "fraction_of_memcpy": gc / gm},
        {"what": "Rust publisher thread -> iceoryx2 -> add_batch", "gb_per_s": gt, "fraction_of_memcpy": gt / gm,
         "observations_per_s": gt * 1e9 / (4 * a.dim) as f64},
    ]);
    let cpu = std::fs::read_to_string("/proc/cpuinfo").ok().and_then(|s| s.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())).unwrap_or_default();
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0);
    let command = format!("lumos bench ingest --dim {} --steps {} --worlds {} --batches {} --repeats {} --json", a.dim, a.steps, a.worlds, a.batches, a.repeats);
    if a.json {
        println!("{}", serde_json::json!({"bench": "ingest", "batch_floats": n, "batch_bytes": n * 4, "batches": a.batches, "repeats": a.repeats, "rows": rows, "command": command, "machine": format!("{cpu}, {cores} cores")}));
    } else {
        println!("batch {} steps x {} worlds x {} floats = {} KB, {} batches, medians of {} repeats", a.steps, a.worlds, a.dim, n * 4 / 1024, a.batches, a.repeats);
        for r in rows.as_array().into_iter().flatten() {
            println!("{:>52}  {:7.2} GB/s  {:5.2} of memcpy", r["what"].as_str().unwrap_or(""), r["gb_per_s"].as_f64().unwrap_or(f64::NAN), r["fraction_of_memcpy"].as_f64().unwrap_or(f64::NAN));
        }
    }
    Ok(())
}

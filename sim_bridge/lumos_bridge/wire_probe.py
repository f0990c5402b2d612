"""Cross-language contract probe (used by `runtime/service/tests/cross_language.rs`).

Opens a run's services like a simulator does, waits for ONE job from the Rust side and
answers with ONE observation batch whose every header field and element is derived from
the job by a fixed rule, so the Rust test can check both directions of the contract:

    batch.seq = job.seed            batch.job_id = job.job_id      batch.chunk_id = job.chunk_id
    batch.rollout_begin = job.rollout_begin                        batch.task_hash = job.task_hash
    batch.kind = OBS   batch.role = job.role   batch.sim_id = job.sim_id
    batch.step_begin = job.horizon  batch.num_steps = 1  batch.num_worlds = job.num_worlds
    batch.obs_dim = len(payload) / num_worlds   batch.act_dim = job.act_dim
    batch.source_obs_dim = job.kind  batch.pid = os.getpid()
    payload[i] = 2 * job_payload[i] + 1   (float32, written straight into the loaned sample)
"""

from __future__ import annotations

import ctypes
import os
import sys
import time

import numpy as np

from . import wire


def main() -> int:
    import iceoryx2 as iox2

    run_id, sim_id = sys.argv[1], int(sys.argv[2])
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
    obs = (node.service_builder(iox2.ServiceName.new(wire.obs_service(run_id)))
           .publish_subscribe(iox2.Slice[ctypes.c_float]).user_header(wire.BatchHeader).open())
    pub = obs.publisher_builder().initial_max_slice_len(1 << 12) \
        .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo).create()
    jobs = (node.service_builder(iox2.ServiceName.new(wire.jobs_service(run_id, sim_id)))
            .publish_subscribe(iox2.Slice[ctypes.c_float]).user_header(wire.JobHeader).open())
    sub = jobs.subscriber_builder().create()
    # Tell the Rust side we are connected (an empty HELLO), then wait for the job.
    hello = wire.BatchHeader(magic=wire.MAGIC, version=wire.WIRE_VERSION, kind=wire.BATCH_HELLO,
                             sim_id=sim_id, pid=os.getpid())
    s = pub.loan_slice_uninit(0)
    ctypes.memmove(s.user_header_ptr, ctypes.byref(hello), ctypes.sizeof(hello))
    s.assume_init().send()
    deadline = time.monotonic() + 30
    while (sample := sub.receive()) is None:
        if time.monotonic() > deadline:
            print("wire_probe: no job within 30 s", file=sys.stderr)
            return 1
        time.sleep(0.001)
    job = wire.JobHeader.from_buffer_copy(
        ctypes.string_at(sample.user_header_ptr, ctypes.sizeof(wire.JobHeader)))
    n = sample.header.number_of_elements  # Slice.len() reports bytes in iceoryx2 0.10
    data = np.ctypeslib.as_array((ctypes.c_float * n).from_address(sample.payload_ptr)).copy()
    sample.delete()
    out = 2 * data + 1
    h = wire.BatchHeader(
        magic=wire.MAGIC, version=wire.WIRE_VERSION, task_hash=job.task_hash, seq=job.seed,
        job_id=job.job_id, chunk_id=job.chunk_id, rollout_begin=job.rollout_begin,
        kind=wire.BATCH_OBS, role=job.role, sim_id=job.sim_id, step_begin=job.horizon,
        num_steps=1, num_worlds=job.num_worlds, obs_dim=n // max(job.num_worlds, 1),
        act_dim=job.act_dim, source_obs_dim=job.kind, pid=os.getpid())
    s = pub.loan_slice_uninit(n)
    ctypes.memmove(s.user_header_ptr, ctypes.byref(h), ctypes.sizeof(h))
    view = np.ctypeslib.as_array((ctypes.c_float * n).from_address(s.payload_ptr))
    np.copyto(view, out.astype(np.float32))
    s.assume_init().send()
    # Stay alive until the Rust side has read the sample (it closes our job service).
    time.sleep(0.5)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""A lumos simulator process: receives jobs over iceoryx2, publishes observation batches.

Started by the Rust runtime (`lumos calibrate` spawns `--sims K` of these), one per core
group. It serves both roles of one task: role "source" produces source observations,
role "target" the transformed target observations, each through the same `Simulator` API
(`lumos_bridge.tasks.make_simulator`).

Protocol (contract in `wire.py`, mirrored in `runtime/wire`):
  1. open the run's observation service (created by the runtime) and this simulator's job
     service; publish a HELLO batch (dimensions + action bounds);
  2. for every OPEN_LOOP job chunk: simulate `num_worlds` rollouts, publish the observations
     as OBS batches of whole steps (grouped up to PREFERRED_BATCH_ELEMS floats, one step at
     most MAX_BATCH_ELEMS), written straight into the loaned
     shared-memory sample, then a CHUNK_DONE batch; a failure becomes an ERROR batch;
  3. on SHUTDOWN (or when the runtime process disappears) publish BYE and exit.

Run by hand for debugging: `python -m lumos_bridge.sim --run-id R --sim-id 0 --task rotated-swimmer`.
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import os
import sys
import time

import numpy as np

from . import wire


@dataclasses.dataclass
class Args:
    run_id: str
    sim_id: int
    task: str
    threads: int = 1
    target_env: str | None = None
    source: str | None = None
    parent_pid: int = 0
    log_every: float = 0.0
    backend: str = "cpu"
    deploy_wait: str = "spin"
    pin_cpu: int = -1


def parse_args(argv: list[str] | None = None) -> Args:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run-id", required=True)
    p.add_argument("--sim-id", type=int, required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--target-env", default=None)
    p.add_argument("--source", default=None)
    p.add_argument("--parent-pid", type=int, default=0,
                   help="exit when this process is gone (the runtime)")
    p.add_argument("--backend", default="cpu", choices=["cpu", "warp"],
                   help="simulator backend: MuJoCo C (cpu) or mujoco-warp (warp)")
    p.add_argument("--deploy-wait", default="spin", choices=["spin", "polite"],
                   help="deployment loop: busy-wait for actions (spin) or sleep on an "
                        "iceoryx2 event (polite)")
    p.add_argument("--pin-cpu", type=int, default=-1,
                   help="pin this process to one CPU (-1: no pinning)")
    p.add_argument("--log-every", type=float, default=0.0,
                   help="print env steps/s to stderr every N seconds (0: never)")
    ns = p.parse_args(argv)
    return Args(**vars(ns))


def _steps_per_batch(n: int, d: int) -> int:
    """Steps of an n-world, d-dim chunk per OBS batch: grouped up to PREFERRED_BATCH_ELEMS;
    a single step above MAX_BATCH_ELEMS cannot be sent (the runtime sizes chunks below it)."""
    if n * d > wire.MAX_BATCH_ELEMS:
        raise ValueError(f"one step of {n} worlds x {d} floats exceeds the batch limit of "
                         f"{wire.MAX_BATCH_ELEMS} floats: use chunks of at most "
                         f"{wire.MAX_BATCH_ELEMS // max(d, 1)} worlds")
    return max(1, wire.PREFERRED_BATCH_ELEMS // max(n * d, 1))


class FatalError(Exception):
    """An error that makes this simulator useless (reported once, then exit code 2)."""


class SimProcess:
    def __init__(self, args: Args):
        import iceoryx2 as iox2  # imported late so `--help` works without shared memory

        from .tasks import make_simulator

        self.iox2 = iox2
        self.args = args
        self.task_hash = wire.task_hash(args.task)
        self.seq = 0
        self.pid = os.getpid()
        self._make_simulator = make_simulator
        self._sims: dict[int, object] = {}
        iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
        self.node = (
            iox2.NodeBuilder.new()
            .name(iox2.NodeName.new(f"lumos-sim-{args.sim_id}"))
            .create(iox2.ServiceType.Ipc)
        )
        try:
            obs_service = (
                self.node.service_builder(iox2.ServiceName.new(wire.obs_service(args.run_id)))
                .publish_subscribe(iox2.Slice[ctypes.c_float])
                .user_header(wire.BatchHeader)
                .open()
            )
        except Exception as e:  # noqa: BLE001 - one line naming the run
            raise FatalError(f"cannot join run '{args.run_id}': no runtime serves it ({e})") from e
        self.publisher = (
            obs_service.publisher_builder()
            .initial_max_slice_len(1 << 16)
            .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
            .backpressure_strategy(iox2.BackpressureStrategy.RetryUntilDelivered)
            .create()
        )
        # The runtime creates one job service per simulator slot, with a single subscriber:
        # a process started by hand on a live run (another task, a second sim 0) is refused
        # here, before it can publish anything.
        try:
            job_service = (
                self.node.service_builder(
                    iox2.ServiceName.new(wire.jobs_service(args.run_id, args.sim_id)))
                .publish_subscribe(iox2.Slice[ctypes.c_float])
                .user_header(wire.JobHeader)
                .open()
            )
        except Exception as e:  # noqa: BLE001 - one line naming the slot
            raise FatalError(f"cannot join run '{args.run_id}' as simulator {args.sim_id}: "
                             f"the run has no such simulator slot ({e})") from e
        try:
            self.jobs = job_service.subscriber_builder().create()
        except Exception as e:  # noqa: BLE001 - one line naming the slot
            raise FatalError(f"cannot join run '{args.run_id}' as simulator {args.sim_id}: "
                             f"that slot is taken by a running simulator ({e})") from e
        # Both roles are created up front so that a bad task or a bad --target-env fails
        # before any job is accepted, with the simulator's own one-line message.
        for role in (wire.ROLE_SOURCE, wire.ROLE_TARGET):
            self._sims[role] = self._make_simulator(
                args.task, "source" if role == wire.ROLE_SOURCE else "target",
                args.threads, target_env=args.target_env, source=args.source,
                backend=args.backend)
        self.src = self._sims[wire.ROLE_SOURCE]
        self.tgt = self._sims[wire.ROLE_TARGET]
        if self.src.act_dim != self.tgt.act_dim:
            raise FatalError(
                f"task {args.task}: source act_dim {self.src.act_dim} != target act_dim {self.tgt.act_dim}")
        self._policy = None
        self._deploy = None  # deployment ports, opened by the first DEPLOY job
        self.steps_done = 0
        self.t_start = time.perf_counter()
        self.t_log = self.t_start

    # -- publishing ---------------------------------------------------------------------
    def _header(self, kind: int, role: int, job=None, **kw) -> wire.BatchHeader:
        h = wire.BatchHeader()
        h.magic = wire.MAGIC
        h.version = wire.WIRE_VERSION
        h.task_hash = self.task_hash
        h.seq = self.seq
        h.kind = kind
        h.role = role
        h.sim_id = self.args.sim_id
        h.obs_dim = self.tgt.obs_dim if role == wire.ROLE_TARGET else self.src.obs_dim
        h.act_dim = self.src.act_dim
        h.source_obs_dim = self.src.obs_dim
        h.pid = self.pid
        if job is not None:
            h.job_id = job.job_id
            h.chunk_id = job.chunk_id
            h.rollout_begin = job.rollout_begin
            h.num_worlds = job.num_worlds
        for k, v in kw.items():
            setattr(h, k, v)
        return h

    def _send(self, header: wire.BatchHeader, payload: np.ndarray | None) -> None:
        """Loans a sample, writes header and payload (cast to f32) straight into it, sends."""
        n = 0 if payload is None else int(payload.size)
        sample = self.publisher.loan_slice_uninit(n)
        ctypes.memmove(sample.user_header_ptr, ctypes.byref(header), ctypes.sizeof(header))
        if n:
            view = np.ctypeslib.as_array(
                (ctypes.c_float * n).from_address(sample.payload_ptr))
            np.copyto(view, payload.reshape(-1), casting="same_kind")
        sample.assume_init().send()
        self.seq += 1

    def _send_obs(self, job, obs: np.ndarray) -> None:
        """Publishes obs (horizon, n, d) in step slices, written straight into shared memory."""
        horizon, n, d = obs.shape
        steps_per_batch = _steps_per_batch(n, d)
        for s in range(0, horizon, steps_per_batch):
            k = min(steps_per_batch, horizon - s)
            header = self._header(wire.BATCH_OBS, job.role, job,
                                  step_begin=s, num_steps=k)
            self._send(header, obs[s:s + k])

    def _send_obs_streamed(self, job, base, linear, actions: np.ndarray) -> None:
        """Publishes a chunk from a backend with `iter_open_loop` (the warp backend): each env
        step's float32 rows go straight into the loaned sample (after the target's linear
        map, in float32, when `linear` = (R^T, c)), up to PREFERRED_BATCH_ELEMS floats per sample;
        no (horizon, n, d) array is assembled. If the simulator raises (e.g. a contact
        overflow), the partly written sample is dropped unsent and the error propagates."""
        n, horizon = int(job.num_worlds), int(job.horizon)
        d = linear[0].shape[1] if linear is not None else base.obs_dim
        seeds = np.empty((n, 4), np.uint64)
        seeds[:, 0], seeds[:, 1], seeds[:, 2] = job.seed, job.role, job.job_id
        seeds[:, 3] = np.arange(job.rollout_begin, job.rollout_begin + n, dtype=np.uint64)
        steps_per_batch = _steps_per_batch(n, d)
        sample = view = None
        s0 = 0
        for t, rows in base.iter_open_loop(actions, seeds, horizon):
            if rows.shape != (n, base.obs_dim):
                raise ValueError(f"simulator returned rows of shape {rows.shape} at step {t}, "
                                 f"expected {(n, base.obs_dim)}")
            if sample is None:
                s0, k = t, min(steps_per_batch, horizon - t)
                sample = self.publisher.loan_slice_uninit(k * n * d)
                view = np.ctypeslib.as_array(
                    (ctypes.c_float * (k * n * d)).from_address(sample.payload_ptr)).reshape(k, n, d)
            dst = view[t - s0]
            if linear is None:
                np.copyto(dst, rows, casting="same_kind")
            else:
                np.matmul(rows, linear[0], out=dst, casting="same_kind")
                dst += linear[1]
            if t - s0 + 1 == view.shape[0]:
                header = self._header(wire.BATCH_OBS, job.role, job, step_begin=s0,
                                      num_steps=view.shape[0])
                ctypes.memmove(sample.user_header_ptr, ctypes.byref(header), ctypes.sizeof(header))
                sample.assume_init().send()
                self.seq += 1
                sample = view = None
        if sample is not None:
            raise ValueError(f"simulator stopped after step {s0 + view.shape[0] - 1}, "
                             f"horizon {horizon}")

    @staticmethod
    def _streaming(sim):
        """(base simulator with iter_open_loop, None | (R^T, c) float32) or None.

        A target is a TransformedSimulator around the backend; its linear transformations
        (source, rotated, fusion: T(x) = R x + c) are applied here per env step, in float32,
        as a matmul straight into the sample; any other family keeps the array path."""
        base = getattr(sim, "base", sim)
        if not hasattr(base, "iter_open_loop"):
            return None
        transform = getattr(sim, "transform", None) if base is not sim else None
        if transform is None:
            return base, None
        if transform.family not in ("source", "rotated", "fusion"):
            return None
        r, c = transform.matrix()
        return base, (np.ascontiguousarray(r.T, np.float32), c.astype(np.float32))

    def hello(self) -> None:
        bounds = np.concatenate([self.src.act_low, self.src.act_high]).astype(np.float32)
        self._send(self._header(wire.BATCH_HELLO, wire.ROLE_TARGET), bounds)

    def send_error(self, job, message: str) -> None:
        raw = message.encode()[:4000]
        padded = raw + b"\0" * (-len(raw) % 4)
        payload = np.frombuffer(padded, dtype=np.float32)
        h = self._header(wire.BATCH_ERROR, job.role if job else 0, job)
        h.num_worlds = len(raw)
        self._send(h, payload)

    # -- jobs ---------------------------------------------------------------------------
    def run_job(self, job, actions: np.ndarray) -> None:
        sim = self._sims.get(job.role)
        if sim is None:
            raise ValueError(f"unknown role {job.role}")
        if job.act_dim != sim.act_dim:
            raise ValueError(f"job act_dim {job.act_dim} != simulator act_dim {sim.act_dim}")
        stream = self._streaming(sim)
        if stream is not None:
            self._send_obs_streamed(job, stream[0], stream[1], actions)
        else:
            seeds = [(int(job.seed), int(job.role), int(job.job_id), int(r))
                     for r in range(job.rollout_begin, job.rollout_begin + job.num_worlds)]
            obs = sim.open_loop(actions, seeds, int(job.horizon))
            expected = (job.horizon, job.num_worlds, sim.obs_dim)
            if obs.shape != expected:
                raise ValueError(f"simulator returned obs of shape {obs.shape}, expected {expected}")
            self._send_obs(job, obs)
        self._send(self._header(wire.BATCH_CHUNK_DONE, job.role, job,
                                num_steps=job.horizon), None)
        self.steps_done += job.num_worlds * job.horizon
        if self.args.log_every > 0:
            now = time.perf_counter()
            if now - self.t_log >= self.args.log_every:
                rate = self.steps_done / (now - self.t_start)
                print(f"[sim {self.args.sim_id}] {self.steps_done} obs, {rate:.0f}/s",
                      file=sys.stderr, flush=True)
                self.t_log = now

    def run_policy_rollout(self, job) -> None:
        from .policy import SourcePolicy, source_anchored_actions

        if self._policy is None:
            self._policy = SourcePolicy(self.src.source, self.src.act_low, self.src.act_high)
        seed = (int(job.seed), int(job.role), int(job.job_id), int(job.rollout_begin))
        actions = source_anchored_actions(self.src, self._policy, seed, int(job.horizon))
        self._send(self._header(wire.BATCH_ACTIONS, wire.ROLE_SOURCE, job,
                                num_steps=job.horizon), actions)

    # -- deployment (closed loop) ----------------------------------------------------------
    # Same seeds for every row of a deployment: world w starts from (seed, DEPLOY_TAG, w) and
    # auto-resets with that seed's episode counter, whatever the role, so the source row,
    # the lifted target row and the raw target row see the same initial states.
    DEPLOY_TAG = 7
    LATENCY_CHUNK = 1 << 16

    def _open_deploy_ports(self) -> dict:
        if self._deploy is not None:
            return self._deploy
        iox2, a = self.iox2, self.args
        name = wire.actions_service(a.run_id, a.sim_id)
        svc = (self.node.service_builder(iox2.ServiceName.new(name))
               .publish_subscribe(iox2.Slice[ctypes.c_float])
               .user_header(wire.BatchHeader)
               .open())
        ports = {"actions": svc.subscriber_builder().create(), "listener": None, "notifier": None}
        if a.deploy_wait == "polite":
            ev = (self.node.service_builder(iox2.ServiceName.new(wire.event_of(name)))
                  .event().open())
            ports["listener"] = ev.listener_builder().create()
            obs_ev = (self.node.service_builder(
                iox2.ServiceName.new(wire.event_of(wire.obs_service(a.run_id)))).event().open())
            ports["notifier"] = obs_ev.notifier_builder().create()
        self._deploy = ports
        return ports

    def _shutdown_requested(self) -> bool:
        """A SHUTDOWN job waiting (the runtime ends a deployment whose policy died)."""
        sample = self.jobs.receive()
        if sample is None:
            return False
        job = wire.JobHeader.from_buffer_copy(
            ctypes.string_at(sample.user_header_ptr, ctypes.sizeof(wire.JobHeader)))
        sample.delete()
        return job.kind == wire.JOB_SHUTDOWN

    def run_deploy(self, job) -> None:
        """Closed-loop episodes (see JOB_DEPLOY). The hot loop touches shared memory only
        through preallocated ctypes/numpy buffers and memmove: every Python object built per
        step costs microseconds of the loop's latency."""
        sim = self._sims.get(job.role)
        if sim is None:
            raise ValueError(f"unknown role {job.role}")
        ports = self._open_deploy_ports()
        n, episodes = int(job.num_worlds), int(job.horizon)
        if n < 1 or episodes < 1:
            raise ValueError(f"deploy job needs worlds >= 1 and episodes >= 1, got {n}, {episodes}")
        d, a = sim.obs_dim, sim.act_dim
        # rollout_begin carries the episode step limit of a deployment (0: the task's own).
        chain, node = [], sim
        while node is not None:
            chain.append((node, node.max_episode_steps))
            node = getattr(node, "base", None)
        try:
            if job.rollout_begin:
                for node, _ in chain:
                    node.max_episode_steps = int(job.rollout_begin)
            self._deploy_loop(job, sim, ports, n, episodes, d, a)
        finally:
            for node, limit in chain:
                node.max_episode_steps = limit

    def _deploy_loop(self, job, sim, ports, n: int, episodes: int, d: int, a: int) -> None:
        obs = sim.reset([(int(job.seed), self.DEPLOY_TAG, w) for w in range(n)])
        ret = np.zeros(n)
        length = np.zeros(n, np.int64)
        done = np.zeros(n, np.int64)
        lat = np.empty(self.LATENCY_CHUNK, np.float32)
        nlat = 0
        step = 0
        clock = time.perf_counter_ns
        memmove = ctypes.memmove
        sub, listener, notifier = ports["actions"], ports["listener"], ports["notifier"]
        publisher = self.publisher
        hdr = self._header(wire.BATCH_STEP, job.role, job, step_begin=0, num_steps=1, num_worlds=n)
        hsize = ctypes.sizeof(wire.BatchHeader)
        haddr = ctypes.addressof(hdr)
        obs32 = np.empty((n, d), np.float32)
        obs_ptr, obs_bytes = obs32.ctypes.data, obs32.nbytes
        act = np.empty((n, a), np.float32)
        act_ptr, act_bytes = act.ctypes.data, act.nbytes
        ahdr = wire.BatchHeader()
        ahaddr = ctypes.addressof(ahdr)
        timeout_ms = self.iox2.Duration.from_millis(50) if listener is not None else None
        check_every = 20 if listener is not None else 1 << 16
        while (done < episodes).any():
            np.copyto(obs32, obs, casting="same_kind")
            hdr.seq = self.seq
            hdr.step_begin = step
            t0 = clock()
            sample = publisher.loan_slice_uninit(n * d)
            memmove(sample.user_header_ptr, haddr, hsize)
            memmove(sample.payload_ptr, obs_ptr, obs_bytes)
            sample.assume_init().send()
            self.seq += 1
            if notifier is not None:
                notifier.notify()
            polls = 0
            while True:
                got = sub.receive()
                if got is not None:
                    break
                polls += 1
                if timeout_ms is not None:
                    listener.timed_wait(timeout_ms)
                elif polls & 4095 == 0:
                    os.sched_yield()  # never starve a process sharing this core
                if polls % check_every == 0 and (self._shutdown_requested() or not self.parent_alive()):
                    return  # stopped by the runtime: no CHUNK_DONE, the deployment is incomplete
            memmove(ahaddr, got.user_header_ptr, hsize)
            k = got.header.number_of_elements
            if (ahdr.kind != wire.BATCH_STEP_ACTIONS or ahdr.job_id != job.job_id
                    or ahdr.step_begin != step or ahdr.num_worlds != n or k != n * a):
                got.delete()
                raise ValueError(
                    f"deploy step {step}: got actions kind {ahdr.kind} job {ahdr.job_id} step "
                    f"{ahdr.step_begin} worlds {ahdr.num_worlds} ({k} values), expected job "
                    f"{job.job_id} step {step} worlds {n} ({n * a} values)")
            memmove(act_ptr, got.payload_ptr, act_bytes)
            got.delete()
            lat[nlat] = (clock() - t0) * 1e-3
            nlat += 1
            if nlat == lat.size:
                self._send(self._header(wire.BATCH_LATENCY, job.role, job, num_worlds=nlat), lat)
                nlat = 0
            obs, reward, term, trunc = sim.step(act)
            active = done < episodes
            ret += np.where(active, reward, 0.0)
            length += active
            finished = np.flatnonzero((term | trunc) & active)
            if finished.size:
                rows = np.stack([finished, done[finished], ret[finished], length[finished]], axis=1)
                self._send(self._header(wire.BATCH_EPISODE, job.role, job, step_begin=step,
                                        num_worlds=len(finished)), rows)
                done[finished] += 1
                ret[finished] = 0.0
                length[finished] = 0
            step += 1
        if nlat:
            self._send(self._header(wire.BATCH_LATENCY, job.role, job, num_worlds=nlat), lat[:nlat])
        self._send(self._header(wire.BATCH_CHUNK_DONE, job.role, job, num_steps=step,
                                num_worlds=n), None)

    def parent_alive(self) -> bool:
        if self.args.parent_pid <= 0:
            return True
        try:
            os.kill(self.args.parent_pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True

    def serve(self) -> int:
        self.hello()
        idle = 0
        last_parent_check = time.monotonic()
        while True:
            sample = self.jobs.receive()
            if sample is None:
                idle += 1
                # Spin briefly, then back off: jobs arrive in bursts and a sleeping
                # simulator must not cost the runtime a core.
                time.sleep(0 if idle < 100 else 0.0005)
                now = time.monotonic()
                if now - last_parent_check > 0.5:
                    last_parent_check = now
                    if not self.parent_alive():
                        return 0
                continue
            idle = 0
            job = wire.JobHeader.from_buffer_copy(
                ctypes.string_at(sample.user_header_ptr, ctypes.sizeof(wire.JobHeader)))
            # The element count comes from the iceoryx2 header: iceoryx2 0.10's Python
            # `Slice.len()` of a received sample reports bytes, not elements.
            n = sample.header.number_of_elements
            actions = np.ctypeslib.as_array(
                (ctypes.c_float * n).from_address(sample.payload_ptr)).copy() if n else np.zeros(0, np.float32)
            sample.delete()
            if job.magic != wire.MAGIC or job.version != wire.WIRE_VERSION:
                self.send_error(job, f"bad job header magic/version {job.magic:#x}/{job.version}")
                continue
            if job.kind == wire.JOB_SHUTDOWN:
                self._send(self._header(wire.BATCH_BYE, wire.ROLE_TARGET), None)
                return 0
            if job.kind == wire.JOB_DEPLOY:
                try:
                    self.run_deploy(job)
                except Exception as e:  # noqa: BLE001 - reported to the runtime
                    self.send_error(job, f"{type(e).__name__}: {e}")
                continue
            if job.kind == wire.JOB_POLICY_ROLLOUT:
                try:
                    self.run_policy_rollout(job)
                except Exception as e:  # noqa: BLE001 - reported to the runtime
                    self.send_error(job, f"{type(e).__name__}: {e}")
                continue
            if job.kind != wire.JOB_OPEN_LOOP:
                self.send_error(job, f"unknown job kind {job.kind}")
                continue
            if job.task_hash != self.task_hash:
                self.send_error(job, "job is for another task (task hash mismatch)")
                continue
            try:
                if job.act_dim == 0 or n % job.act_dim:
                    raise ValueError(f"action payload of {n} floats is not a multiple of act_dim {job.act_dim}")
                self.run_job(job, actions.reshape(-1, job.act_dim))
            except Exception as e:  # noqa: BLE001 - reported to the runtime, which decides
                self.send_error(job, f"{type(e).__name__}: {e}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.pin_cpu >= 0:
        try:
            os.sched_setaffinity(0, {args.pin_cpu})
        except OSError as e:
            print(f"lumos-sim: cannot pin to CPU {args.pin_cpu}: {e}", file=sys.stderr, flush=True)
            return 2
    try:
        proc = SimProcess(args)
    except Exception as e:  # noqa: BLE001 - one line for the runtime to show the user
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"lumos-sim: {msg}", file=sys.stderr, flush=True)
        return 2
    return proc.serve()


if __name__ == "__main__":
    sys.exit(main())

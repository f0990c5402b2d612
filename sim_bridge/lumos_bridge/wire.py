"""Payload contract, Python side. Mirror of `runtime/wire/src/lib.rs`; change both together.

Headers are iceoryx2 user headers (`ctypes.Structure` with the same `type_name` as the Rust
`#[type_name]`), payloads are `iox2.Slice[ctypes.c_float]` (type name `f32` on both sides).
"""

from __future__ import annotations

import ctypes

MAGIC = 0x534F4D4C
WIRE_VERSION = 1

# JobKind
JOB_OPEN_LOOP = 1
JOB_SHUTDOWN = 2
JOB_POLICY_ROLLOUT = 3
JOB_DEPLOY = 4

# BatchKind
BATCH_HELLO = 1
BATCH_OBS = 2
BATCH_CHUNK_DONE = 3
BATCH_ERROR = 4
BATCH_BYE = 5
BATCH_ACTIONS = 6
BATCH_STEP = 7
BATCH_STEP_ACTIONS = 8
BATCH_EPISODE = 9
BATCH_LATENCY = 10

# Role
ROLE_SOURCE = 0
ROLE_TARGET = 1
ROLES = {"source": ROLE_SOURCE, "target": ROLE_TARGET}

POLICY_SIM_ID = 0xFFFFFFF0
STEP_BUFFER = 4
MAX_BATCH_ELEMS = 1 << 22
PREFERRED_BATCH_ELEMS = 1 << 20
OBS_BUFFER = 16
JOB_BUFFER = 8


class JobHeader(ctypes.Structure):
    """Runtime -> simulator work order; payload: actions [horizon][act_dim] f32."""

    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("version", ctypes.c_uint32),
        ("task_hash", ctypes.c_uint64),
        ("job_id", ctypes.c_uint64),
        ("chunk_id", ctypes.c_uint64),
        ("rollout_begin", ctypes.c_uint64),
        ("seed", ctypes.c_uint64),
        ("kind", ctypes.c_uint32),
        ("role", ctypes.c_uint32),
        ("num_worlds", ctypes.c_uint32),
        ("horizon", ctypes.c_uint32),
        ("act_dim", ctypes.c_uint32),
        ("sim_id", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "lumos_JobHeader"


class BatchHeader(ctypes.Structure):
    """Simulator -> runtime batch; payload: observations [num_steps][num_worlds][obs_dim] f32."""

    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("version", ctypes.c_uint32),
        ("task_hash", ctypes.c_uint64),
        ("seq", ctypes.c_uint64),
        ("job_id", ctypes.c_uint64),
        ("chunk_id", ctypes.c_uint64),
        ("rollout_begin", ctypes.c_uint64),
        ("kind", ctypes.c_uint32),
        ("role", ctypes.c_uint32),
        ("sim_id", ctypes.c_uint32),
        ("step_begin", ctypes.c_uint32),
        ("num_steps", ctypes.c_uint32),
        ("num_worlds", ctypes.c_uint32),
        ("obs_dim", ctypes.c_uint32),
        ("act_dim", ctypes.c_uint32),
        ("source_obs_dim", ctypes.c_uint32),
        ("pid", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "lumos_BatchHeader"


assert ctypes.sizeof(JobHeader) == 72, ctypes.sizeof(JobHeader)
assert ctypes.sizeof(BatchHeader) == 88, ctypes.sizeof(BatchHeader)


def task_hash(name: str) -> int:
    """64-bit FNV-1a of the task name (same as `lumos_wire::task_hash`)."""
    h = 0xCBF29CE484222325
    for b in name.encode():
        h ^= b
        h = (h * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def jobs_service(run_id: str, sim_id: int) -> str:
    return f"lumos/{run_id}/sim/{sim_id}/jobs"


def obs_service(run_id: str) -> str:
    return f"lumos/{run_id}/obs"


def lifted_service(run_id: str) -> str:
    return f"lumos/{run_id}/lifted"


def actions_service(run_id: str, sim_id: int) -> str:
    return f"lumos/{run_id}/sim/{sim_id}/actions"


def event_of(data_service: str) -> str:
    """Event service that wakes the reader of `data_service` (polite mode)."""
    return f"{data_service}/ev"

//! The simulator processes of a run: spawning, their stderr, and exit status.

use std::process::{Command, ExitStatus, Stdio};

use crate::child::CapturedChild;
use crate::project::Project;

/// Errors of starting or supervising simulator processes.
#[derive(Debug, thiserror::Error)]
pub enum FleetError {
    /// The interpreter could not be started.
    #[error("cannot start simulator {sim} ({python}): {source}")]
    Spawn {
        /// Simulator id.
        sim: usize,
        /// Interpreter.
        python: String,
        /// Cause.
        source: std::io::Error,
    },
    /// A simulator exited before or during the run; `message` is its last stderr line.
    #[error("simulator {sim} exited ({status}): {message}")]
    Exited {
        /// Simulator id.
        sim: usize,
        /// Exit status as text.
        status: String,
        /// Its last words.
        message: String,
    },
}

/// How to start each simulator.
#[derive(Debug, Clone)]
pub struct SimLaunch {
    /// Task name as the simulator knows it (built-in name, or the user target's label).
    pub task: String,
    /// `pkg.module:make_env` for a user's own target.
    pub target_env: Option<String>,
    /// Registered source of a user's own target.
    pub source: Option<String>,
    /// MuJoCo threads per simulator.
    pub threads: usize,
    /// Simulator backend: `cpu` (MuJoCo C) or `warp` (mujoco-warp).
    pub backend: String,
    /// Further arguments for `lumos_bridge.sim` (deployment wait mode, CPU pinning).
    pub extra_args: Vec<String>,
}

struct SimProc {
    proc: CapturedChild,
    reaped: bool,
    signalled: bool,
}

/// The running simulators of one run. Dropping the fleet kills whatever is still running.
pub struct Fleet {
    procs: Vec<SimProc>,
}

impl Fleet {
    /// Starts `count` simulators of run `run_id`.
    pub fn spawn(project: &Project, run_id: &str, count: usize, launch: &SimLaunch) -> Result<Self, FleetError> {
        let mut procs = Vec::with_capacity(count);
        let mut pythonpath = project.python_path().into_os_string();
        if let Some(old) = std::env::var_os("PYTHONPATH") {
            pythonpath.push(":");
            pythonpath.push(old);
        }
        for sim in 0..count {
            let mut cmd = Command::new(&project.python);
            cmd.arg("-m").arg("lumos_bridge.sim")
                .args(["--run-id", run_id])
                .args(["--sim-id", &sim.to_string()])
                .args(["--task", &launch.task])
                .args(["--threads", &launch.threads.to_string()])
                .args(["--backend", &launch.backend])
                .args(["--parent-pid", &std::process::id().to_string()])
                .env("PYTHONPATH", &pythonpath)
                // One BLAS thread per simulator: MuJoCo's own threads are what should use the cores.
                .env("OMP_NUM_THREADS", "1")
                .env("OPENBLAS_NUM_THREADS", "1")
                .env("MKL_NUM_THREADS", "1")
                .stdin(Stdio::null())
                .stdout(Stdio::null());
            if let Some(t) = &launch.target_env {
                cmd.args(["--target-env", t]);
            }
            if let Some(s) = &launch.source {
                cmd.args(["--source", s]);
            }
            cmd.args(&launch.extra_args);
            let proc = CapturedChild::spawn(&mut cmd, format!("sim {sim}"), 200).map_err(|e| FleetError::Spawn {
                sim,
                python: project.python.display().to_string(),
                source: e,
            })?;
            procs.push(SimProc { proc, reaped: false, signalled: false });
        }
        Ok(Self { procs })
    }

    /// Number of simulators.
    pub fn len(&self) -> usize {
        self.procs.len()
    }

    /// True when the fleet has no simulators.
    pub fn is_empty(&self) -> bool {
        self.procs.is_empty()
    }

    /// Process id of simulator `sim`.
    pub fn pid(&self, sim: usize) -> u32 {
        self.procs[sim].proc.id()
    }

    /// The last meaningful stderr line of `sim` (a traceback's final line, or a
    /// `lumos-sim:` message).
    pub fn last_words(&self, sim: usize) -> String {
        // Give the reader thread a moment to drain the pipe of a process that just died.
        std::thread::sleep(std::time::Duration::from_millis(50));
        self.procs[sim].proc.last_line("lumos-sim: ")
    }

    /// The first simulator from `from` on that has exited and is not yet reaped (already
    /// known dead and accounted for by the caller), with its exit status.
    fn next_exited(&mut self, from: usize) -> Option<(usize, ExitStatus)> {
        (from..self.procs.len()).find_map(|sim| {
            let p = &mut self.procs[sim];
            if p.reaped {
                return None;
            }
            p.proc.try_wait().ok().flatten().map(|status| (sim, status))
        })
    }

    /// Fails with [`FleetError::Exited`] for the first simulator that has exited (it stays
    /// unreaped).
    pub fn check_alive(&mut self) -> Result<(), FleetError> {
        if let Some((sim, status)) = self.next_exited(0) {
            // The stderr thread may still hold the final line; wait for it.
            std::thread::sleep(std::time::Duration::from_millis(100));
            return Err(FleetError::Exited { sim, status: status.to_string(), message: self.last_words(sim) });
        }
        Ok(())
    }

    /// Simulators that exited since the last call, with their last words. Unlike
    /// [`Fleet::check_alive`] this lets a run go on without them.
    pub fn reap(&mut self) -> Vec<(usize, String)> {
        let mut out = Vec::new();
        let mut from = 0;
        while let Some((sim, status)) = self.next_exited(from) {
            self.procs[sim].reaped = true;
            #[cfg(unix)]
            {
                use std::os::unix::process::ExitStatusExt;
                self.procs[sim].signalled = status.signal().is_some();
            }
            out.push((sim, format!("{status}: {}", self.last_words(sim))));
            from = sim + 1;
        }
        out
    }

    /// Whether simulator `sim` was reaped after being killed by a signal (a crash or
    /// `kill -9`, as opposed to exiting with its own error message).
    pub fn was_killed(&self, sim: usize) -> bool {
        self.procs.get(sim).is_some_and(|p| p.reaped && p.signalled)
    }

    /// Waits up to `timeout` for every simulator to exit; kills the rest.
    pub fn wait_or_kill(&mut self, timeout: std::time::Duration) {
        let deadline = std::time::Instant::now() + timeout;
        for p in &mut self.procs {
            p.proc.wait_or_kill(deadline);
        }
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        for p in &mut self.procs {
            p.proc.kill_and_reap();
        }
    }
}

//! A child process whose stderr is read into a bounded buffer of lines, so that its last
//! words can explain an exit: the simulators of a run ([`crate::fleet::Fleet`]) and the
//! policy process of a deployment.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// A spawned process and the last lines of its stderr.
pub struct CapturedChild {
    child: Child,
    stderr: Arc<Mutex<Vec<String>>>,
}

impl CapturedChild {
    /// Spawns `cmd` with its stderr piped to a reader thread that keeps the last `keep`
    /// lines. With `LUMOS_SIM_STDERR` set, each line is also echoed to our stderr as
    /// `[label] line`.
    pub fn spawn(cmd: &mut Command, label: String, keep: usize) -> std::io::Result<Self> {
        let mut child = cmd.stderr(Stdio::piped()).spawn()?;
        let stderr = Arc::new(Mutex::new(Vec::new()));
        if let Some(pipe) = child.stderr.take() {
            let sink = Arc::clone(&stderr);
            std::thread::spawn(move || {
                for line in BufReader::new(pipe).lines().map_while(Result::ok) {
                    if std::env::var_os("LUMOS_SIM_STDERR").is_some() {
                        eprintln!("[{label}] {line}");
                    }
                    let mut lines = sink.lock().unwrap_or_else(|p| p.into_inner());
                    lines.push(line);
                    let excess = lines.len().saturating_sub(keep);
                    lines.drain(..excess);
                }
            });
        }
        Ok(Self { child, stderr })
    }

    /// Process id.
    pub fn id(&self) -> u32 {
        self.child.id()
    }

    /// The exit status if the process has exited ([`Child::try_wait`]).
    pub fn try_wait(&mut self) -> std::io::Result<Option<ExitStatus>> {
        self.child.try_wait()
    }

    /// The last non-blank stderr line read so far, trimmed and without `prefix` (the
    /// process's own error tag); `(no output)` if there is none. Reads what the reader
    /// thread has collected: a caller that just saw the process exit gives it a moment
    /// first.
    pub fn last_line(&self, prefix: &str) -> String {
        let lines = self.stderr.lock().unwrap_or_else(|p| p.into_inner());
        lines
            .iter()
            .rev()
            .find(|l| !l.trim().is_empty())
            .map(|l| l.trim().trim_start_matches(prefix).to_string())
            .unwrap_or_else(|| "(no output)".to_string())
    }

    /// Waits until `deadline` for the process to exit, then kills it (and reaps it).
    pub fn wait_or_kill(&mut self, deadline: Instant) {
        loop {
            match self.child.try_wait() {
                Ok(Some(_)) => break,
                Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(5)),
                _ => {
                    let _ = self.child.kill();
                    let _ = self.child.wait();
                    break;
                }
            }
        }
    }

    /// Kills the process if it is still running, and reaps it.
    pub fn kill_and_reap(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn exited(c: &mut CapturedChild) -> ExitStatus {
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            if let Some(s) = c.try_wait().unwrap() {
                return s;
            }
            assert!(Instant::now() < deadline, "child did not exit");
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    #[test]
    fn last_line_is_the_last_non_blank_line_without_its_tag() {
        let mut cmd = Command::new("sh");
        cmd.args(["-c", "for i in 1 2 3 4 5; do echo line $i >&2; done; echo 'lumos: error: boom ' >&2; echo >&2; exit 3"]);
        let mut c = CapturedChild::spawn(&mut cmd, "test".into(), 3).unwrap();
        assert_eq!(exited(&mut c).code(), Some(3));
        // The reader thread ends at EOF; give it the moment callers give it.
        std::thread::sleep(Duration::from_millis(200));
        assert_eq!(c.last_line("lumos: error: "), "boom");
        assert_eq!(c.last_line("lumos-sim: "), "lumos: error: boom");
        assert_eq!(c.stderr.lock().unwrap().len(), 3, "only the last `keep` lines are kept");
    }

    #[test]
    fn no_output_and_a_kill_after_the_deadline() {
        let mut cmd = Command::new("sleep");
        cmd.arg("30");
        let mut c = CapturedChild::spawn(&mut cmd, "test".into(), 10).unwrap();
        assert_eq!(c.last_line(""), "(no output)");
        let t = Instant::now();
        c.wait_or_kill(Instant::now() + Duration::from_millis(100));
        assert!(t.elapsed() < Duration::from_secs(10));
        assert!(c.try_wait().unwrap().is_some(), "killed and reaped");
    }
}

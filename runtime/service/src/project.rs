//! Locating the project: the `sim_bridge` package, `models/`, and the Python interpreter.

use std::path::{Path, PathBuf};

/// Errors of [`Project::discover`].
#[derive(Debug, thiserror::Error)]
pub enum ProjectError {
    /// No directory containing `sim_bridge/lumos_bridge` was found.
    #[error("cannot find the lumos project (a directory with sim_bridge/lumos_bridge); set LUMOS_HOME (searched from {searched})")]
    NotFound {
        /// Where the search started.
        searched: String,
    },
    /// The interpreter named by LUMOS_PYTHON or `--python` does not exist.
    #[error("python interpreter {path} does not exist (from {origin})")]
    NoPython {
        /// The path tried.
        path: String,
        /// Where it came from.
        origin: &'static str,
    },
}

/// The project's layout on disk.
#[derive(Debug, Clone)]
pub struct Project {
    /// Project root (holds `sim_bridge/`, `models/`).
    pub root: PathBuf,
    /// Python interpreter that runs the simulator processes.
    pub python: PathBuf,
}

impl Project {
    /// Finds the project: `LUMOS_HOME`, else upwards from the executable, else from the
    /// current directory. The interpreter is `python` if given, else `LUMOS_PYTHON`, else
    /// `<root>/.venv/bin/python`, else `python3` from PATH.
    pub fn discover(python: Option<&Path>) -> Result<Self, ProjectError> {
        let root = Self::find_root()?;
        let python = match python {
            Some(p) => {
                if !p.exists() {
                    return Err(ProjectError::NoPython { path: p.display().to_string(), origin: "--python" });
                }
                p.to_path_buf()
            }
            None => match std::env::var_os("LUMOS_PYTHON") {
                Some(p) => {
                    let p = PathBuf::from(p);
                    if !p.exists() {
                        return Err(ProjectError::NoPython { path: p.display().to_string(), origin: "LUMOS_PYTHON" });
                    }
                    p
                }
                None => {
                    let venv = root.join(".venv/bin/python");
                    if venv.exists() { venv } else { PathBuf::from("python3") }
                }
            },
        };
        Ok(Self { root, python })
    }

    fn is_root(p: &Path) -> bool {
        p.join("sim_bridge/lumos_bridge").is_dir()
    }

    fn find_root() -> Result<PathBuf, ProjectError> {
        if let Some(home) = std::env::var_os("LUMOS_HOME") {
            let home = PathBuf::from(home);
            if Self::is_root(&home) {
                return Ok(home);
            }
            return Err(ProjectError::NotFound { searched: format!("LUMOS_HOME={}", home.display()) });
        }
        let mut starts = Vec::new();
        if let Ok(exe) = std::env::current_exe() {
            starts.push(exe);
        }
        if let Ok(cwd) = std::env::current_dir() {
            starts.push(cwd);
        }
        for start in &starts {
            for dir in start.ancestors() {
                if Self::is_root(dir) {
                    return Ok(dir.to_path_buf());
                }
            }
        }
        Err(ProjectError::NotFound {
            searched: starts.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "),
        })
    }

    /// `models/` directory (`LUMOS_MODELS_DIR` overrides it, for the runtime and the
    /// simulators alike).
    pub fn models(&self) -> PathBuf {
        match std::env::var_os("LUMOS_MODELS_DIR") {
            Some(d) => PathBuf::from(d),
            None => self.root.join("models"),
        }
    }
    /// Directory of task description files (`LUMOS_TASKS_DIR` overrides it, for both the
    /// runtime and the simulators it starts).
    pub fn tasks_dir(&self) -> PathBuf {
        match std::env::var_os("LUMOS_TASKS_DIR") {
            Some(d) => PathBuf::from(d),
            None => self.models().join("tasks"),
        }
    }
    /// Directory put on PYTHONPATH for the simulator processes.
    pub fn python_path(&self) -> PathBuf {
        self.root.join("sim_bridge")
    }
}

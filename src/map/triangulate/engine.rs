//! The COLMAP executable: found on PATH (or `SENSLOC_COLMAP`), run with its log captured, and
//! its failures reported with the log's tail.

use std::path::{Path, PathBuf};
use std::process::Command;

use super::TriangulationError;

/// The command that installs the engine (Debian's `colmap` 3.8 package).
pub const INSTALL_HINT: &str = "bash scripts/setup.sh --mapping";
/// Lines of COLMAP's log carried by an error.
const LOG_TAIL_LINES: usize = 25;

pub struct Colmap {
    exe: PathBuf,
}

impl Colmap {
    /// `SENSLOC_COLMAP` when set, else `colmap` on PATH; checked by running `colmap help`.
    pub fn find() -> Result<Self, TriangulationError> {
        Self::at(std::env::var_os("SENSLOC_COLMAP").map(PathBuf::from).unwrap_or_else(|| PathBuf::from("colmap")))
    }

    /// The COLMAP at `exe`, checked by running `colmap help`.
    pub fn at(exe: PathBuf) -> Result<Self, TriangulationError> {
        match Command::new(&exe).arg("help").output() {
            Ok(o) if String::from_utf8_lossy(&o.stdout).contains("COLMAP") => Ok(Colmap { exe }),
            Ok(_) => Err(TriangulationError::ColmapMissing { exe, why: "it ran but is not COLMAP".into() }),
            Err(e) => Err(TriangulationError::ColmapMissing { exe, why: e.to_string() }),
        }
    }

    /// Runs `colmap <command> <args>`, writing its output to `log`; a non-zero exit is an error
    /// carrying the log's last lines.
    pub fn run(&self, command: &str, args: &[(&str, String)], log: &Path) -> Result<(), TriangulationError> {
        let mut cmd = Command::new(&self.exe);
        cmd.arg(command);
        for (k, v) in args {
            cmd.arg(format!("--{k}")).arg(v);
        }
        let out = cmd.output().map_err(|e| TriangulationError::ColmapMissing { exe: self.exe.clone(), why: e.to_string() })?;
        let mut text = out.stdout;
        text.extend_from_slice(&out.stderr);
        let _ = std::fs::write(log, &text);
        if out.status.success() {
            return Ok(());
        }
        Err(TriangulationError::ColmapFailed { command: command.into(), status: out.status.to_string(), log: log.to_path_buf(), tail: tail(&String::from_utf8_lossy(&text), LOG_TAIL_LINES) })
    }
}

fn tail(text: &str, n: usize) -> String {
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tail_keeps_the_last_lines() {
        assert_eq!(tail("a\nb\nc\n", 2), "b\nc");
        assert_eq!(tail("a", 5), "a");
    }

    #[test]
    fn missing_colmap_names_the_install_command() {
        let e = Colmap::at("/nonexistent/colmap".into()).err().expect("no such program").to_string();
        assert!(e.contains(INSTALL_HINT) && e.contains("/nonexistent/colmap"), "{e}");
        let e = Colmap::at("true".into()).err().expect("`true` is not COLMAP").to_string();
        assert!(e.contains("not COLMAP"), "{e}");
    }

    /// The real COLMAP, made to fail: the error carries its own words from the log.
    #[test]
    fn failing_colmap_carries_its_log_tail() {
        let colmap = Colmap::find().expect("COLMAP (bash scripts/setup.sh --mapping)");
        let d = tempfile::tempdir().unwrap();
        let log = d.path().join("t.log");
        let args = [("database_path", d.path().join("none.db").display().to_string()), ("input_path", "/nonexistent/model".into()), ("output_path", d.path().display().to_string()), ("image_path", d.path().display().to_string()), ("log_to_stderr", "1".into())];
        let e = colmap.run("point_triangulator", &args, &log).unwrap_err();
        let TriangulationError::ColmapFailed { tail, .. } = &e else { panic!("{e}") };
        assert!(!tail.trim().is_empty() && e.to_string().contains("colmap point_triangulator failed"), "{e}");
        assert!(std::fs::read_to_string(&log).unwrap().contains(tail.lines().last().unwrap()), "the tail is the log's end");
    }
}

//! `tacfilm record --episodes N --out DIR`: a session of teleoperated episodes in one folder.
//!
//! Files are `episode_000.mcap`, `episode_001.mcap`, … in `DIR`, numbered on from the highest
//! already there, so a second session in the same folder adds to it (`session.json` keeps the
//! task and prompt, and a session with another task there is refused). After each episode the
//! operator gives the outcome (y/d/n) and what to do with the take: keep it (Enter or `k`),
//! discard it (`x`: moved to `DIR/discarded/`), re-record it (`r`: deleted, recorded again
//! under the same number), or keep it and end the session (`q`). Between episodes is the reset
//! phase: the simulated arm is driven back to its start pose (scripted), and at a terminal the
//! operator resets the scene and presses Enter (or `q` to end the session).

use super::run::LoopArgs;
use anyhow::{bail, ensure, Context, Result};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Mutex, OnceLock};
use std::time::Duration;
use tacfilm::io::{pose_from, pose_rotation, pose_translation, Pose, Robot};

pub const SESSION_FILE: &str = "session.json";

#[derive(serde::Serialize, serde::Deserialize, Debug, PartialEq)]
struct SessionInfo {
    task: String,
    prompt: String,
}

pub struct Session {
    dir: PathBuf,
    next: usize,
    target: usize,
    kept: usize,
    /// Held while the session records.
    _lock: tacfilm::files::OutputLock,
}

/// `episode_NNN.mcap`'s number.
pub fn episode_number(p: &Path) -> Option<usize> {
    let name = p.file_name()?.to_str()?;
    let n = name.strip_prefix("episode_")?.strip_suffix(".mcap")?;
    (!n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
        .then(|| n.parse().ok())
        .flatten()
}

pub fn episode_name(n: usize) -> String {
    format!("episode_{n:03}.mcap")
}

impl Session {
    /// Opens (creating it if needed) the session folder for `target` more episodes.
    pub fn open(dir: &Path, target: usize, a: &LoopArgs) -> Result<Session> {
        ensure!(target > 0, "--episodes must be at least 1");
        if dir.exists() && !dir.is_dir() {
            bail!("--out {}: not a folder", dir.display());
        }
        std::fs::create_dir_all(dir)
            .with_context(|| format!("--out {}: cannot create the folder", dir.display()))?;
        // Two `record` runs into one folder would number their episodes alike.
        let lock = tacfilm::files::OutputLock::acquire(dir, "record")?;
        let info_path = dir.join(SESSION_FILE);
        let want = SessionInfo {
            task: a.task.clone(),
            prompt: a.prompt.clone(),
        };
        match std::fs::read(&info_path) {
            Ok(bytes) => {
                let have: SessionInfo = serde_json::from_slice(&bytes).map_err(|e| {
                    anyhow::anyhow!("{}: not a session file ({e})", info_path.display())
                })?;
                ensure!(
                    have == want,
                    "{}: this folder holds task {:?} with prompt {:?}; give the same --task and \
                     --prompt to add to it, or another --out",
                    info_path.display(),
                    have.task,
                    have.prompt
                );
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                tacfilm::files::write_atomic(&info_path, &serde_json::to_vec_pretty(&want)?)?;
            }
            Err(e) => bail!("{}: {e}", info_path.display()),
        }
        let mut next = 0;
        for e in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
            if let Some(n) = episode_number(&e?.path()) {
                next = next.max(n + 1);
            }
        }
        let s = Session {
            dir: dir.to_path_buf(),
            next,
            target,
            kept: 0,
            _lock: lock,
        };
        // The first file must be creatable: a read-only folder fails before anything connects.
        tacfilm::log::check_new_log_path(&s.next_path())?;
        if next > 0 {
            eprintln!(
                "{}: {next} episode(s) there already; this session adds {target} from {}",
                dir.display(),
                episode_name(next)
            );
        }
        Ok(s)
    }

    pub fn next_path(&self) -> PathBuf {
        self.dir.join(episode_name(self.next))
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn kept(&self) -> usize {
        self.kept
    }

    pub fn target(&self) -> usize {
        self.target
    }

    /// Episodes in the folder, this session's and earlier ones.
    pub fn total(&self) -> usize {
        std::fs::read_dir(&self.dir)
            .map(|rd| {
                rd.filter_map(|e| e.ok())
                    .filter(|e| episode_number(&e.path()).is_some())
                    .count()
            })
            .unwrap_or(0)
    }

    pub fn done(&self) -> bool {
        self.kept >= self.target
    }

    /// Applies the operator's choice to the episode just written; returns where it now is.
    pub fn settle(&mut self, path: &Path, choice: Choice) -> Result<Option<PathBuf>> {
        match choice {
            Choice::Keep | Choice::KeepAndStop => {
                self.kept += 1;
                self.next += 1;
                Ok(Some(path.to_path_buf()))
            }
            Choice::Discard => {
                let dir = self.dir.join("discarded");
                std::fs::create_dir_all(&dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
                let stem = episode_name(self.next)
                    .trim_end_matches(".mcap")
                    .to_string();
                let mut k = 0;
                let to = loop {
                    let p = dir.join(format!("{stem}-{k}.mcap"));
                    if !p.exists() {
                        break p;
                    }
                    k += 1;
                };
                std::fs::rename(path, &to)
                    .with_context(|| format!("moving {} to {}", path.display(), to.display()))?;
                eprintln!("discarded: moved to {}", to.display());
                Ok(Some(to))
            }
            Choice::Rerecord => {
                std::fs::remove_file(path)
                    .with_context(|| format!("removing {}", path.display()))?;
                eprintln!("deleted {}: recording it again", path.display());
                Ok(None)
            }
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Choice {
    Keep,
    Discard,
    Rerecord,
    KeepAndStop,
}

impl Choice {
    pub fn name(self) -> &'static str {
        match self {
            Choice::Keep => "keep",
            Choice::Discard => "discard",
            Choice::Rerecord => "re-record",
            Choice::KeepAndStop => "keep-and-stop",
        }
    }
}

/// The one reader of stdin: every prompt of a session takes its lines from here (a reader per
/// prompt would leave the earlier ones waiting to steal the next line).
fn stdin_lines() -> &'static Mutex<Receiver<Option<String>>> {
    static LINES: OnceLock<Mutex<Receiver<Option<String>>>> = OnceLock::new();
    LINES.get_or_init(|| {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || loop {
            let mut line = String::new();
            let n = std::io::stdin().read_line(&mut line).unwrap_or(0);
            let eof = n == 0;
            if tx.send((!eof).then_some(line)).is_err() || eof {
                break;
            }
        });
        Mutex::new(rx)
    })
}

/// The next line typed at the terminal; `None` at end of input or on Ctrl-C.
pub fn read_line(interrupted: &AtomicBool) -> Option<String> {
    interrupted.store(false, Ordering::SeqCst);
    let rx = stdin_lines().lock().unwrap();
    loop {
        if interrupted.load(Ordering::SeqCst) {
            eprintln!();
            return None;
        }
        match rx.recv_timeout(Duration::from_millis(50)) {
            Ok(l) => return l,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(_) => return None,
        }
    }
}

/// Where the session's answers come from: the terminal, or a script of keys (tests, dry runs).
pub struct Keys {
    script: Option<VecDeque<char>>,
}

impl Keys {
    pub fn new(script: Option<&str>) -> Keys {
        Keys {
            script: script.map(|s| s.chars().filter(|c| !c.is_whitespace()).collect()),
        }
    }

    pub fn scripted(&self) -> bool {
        self.script.is_some()
    }

    fn next_key(&mut self, prompt: &str, interrupted: &AtomicBool) -> Option<char> {
        match &mut self.script {
            Some(q) => {
                let k = q.pop_front();
                eprintln!("{prompt}{}", k.map(String::from).unwrap_or_default());
                k
            }
            None => {
                eprint!("{prompt}");
                let l = read_line(interrupted)?;
                Some(l.trim().chars().next().unwrap_or('\n'))
            }
        }
    }

    /// The outcome from the script (`-` or the end of it: unlabelled).
    pub fn outcome(&mut self) -> Option<super::Outcome> {
        let k = self.next_key(
            "outcome? [y] success  [d] direct  [n] fail  [-] skip: ",
            &AtomicBool::new(false),
        )?;
        <super::Outcome as clap::ValueEnum>::from_str(&k.to_string(), true).ok()
    }

    /// Keep, discard or re-record the take (Enter keeps; Ctrl-C or end of input keeps too).
    pub fn choice(&mut self, interrupted: &AtomicBool) -> Choice {
        loop {
            let Some(k) = self.next_key(
                "[k/Enter] keep  [x] discard  [r] re-record  [q] keep and stop: ",
                interrupted,
            ) else {
                return Choice::Keep;
            };
            match k.to_ascii_lowercase() {
                'k' | '\n' => return Choice::Keep,
                'x' => return Choice::Discard,
                'r' => return Choice::Rerecord,
                'q' => return Choice::KeepAndStop,
                other => eprintln!("{other:?} is not one of k, x, r, q"),
            }
        }
    }

    /// The operator's go for the next episode after resetting the scene: `false` ends the
    /// session. A script answers only when the reset is the operator's.
    pub fn reset(&mut self, scripted_reset: bool, interrupted: &AtomicBool) -> bool {
        if self.scripted() && scripted_reset {
            return true;
        }
        loop {
            match self.next_key(
                "reset the scene, then Enter to record the next episode ([q] end the session): ",
                interrupted,
            ) {
                None => return false,
                Some('q') | Some('Q') => return false,
                Some('\n') | Some('k') => return true,
                Some(other) => eprintln!("{other:?}: Enter records the next episode, q ends"),
            }
        }
    }
}

/// The scripted reset of the simulated arm: back to `start` at most 5 mm per step at the
/// control rate, gripper open, then held. Gives up after 10 s (the arm is held where it is).
pub fn sim_reset(
    robot: &mut dyn Robot,
    start: &Pose,
    hz: f64,
    interrupted: &AtomicBool,
) -> Result<()> {
    let goal = pose_translation(start);
    let rot = pose_rotation(start);
    let period = Duration::from_secs_f64(1.0 / hz);
    for _ in 0..(10.0 * hz) as usize {
        if interrupted.load(Ordering::SeqCst) {
            break;
        }
        let s = robot.read()?;
        let p = pose_translation(&s.o_t_ee);
        let d = [goal[0] - p[0], goal[1] - p[1], goal[2] - p[2]];
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if n < 1e-3 {
            break;
        }
        let k = (0.005 / n).min(1.0);
        robot.command(
            &pose_from(rot, [p[0] + d[0] * k, p[1] + d[1] * k, p[2] + d[2] * k]),
            0.0,
        )?;
        std::thread::sleep(period);
    }
    robot.hold()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_numbers() {
        assert_eq!(episode_number(Path::new("a/episode_007.mcap")), Some(7));
        assert_eq!(episode_number(Path::new("episode_1234.mcap")), Some(1234));
        assert_eq!(episode_number(Path::new("episode_.mcap")), None);
        assert_eq!(episode_number(Path::new("episode_01.mcap.tmp")), None);
        assert_eq!(episode_number(Path::new("other_001.mcap")), None);
        assert_eq!(episode_name(3), "episode_003.mcap");
    }
}

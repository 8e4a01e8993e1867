//! Writing files so that a kill at any moment leaves the previous file or the new one, never
//! half of one, and keeping two processes from writing the same output.
//!
//! Every output the project writes (checkpoints, exports, quantized weights, converted encoders,
//! labels, caches, reports) goes through [`write_atomic`], [`AtomicFile`] or
//! [`commit_temp`]: the bytes go to a temporary file in the destination's folder
//! (`.NAME.tmp-PID-N`, so never mistaken for the output and never shared between two
//! processes), which is synced, renamed over the destination, and the folder synced so the
//! rename itself survives a power cut. A temporary left by a killed process is removed the next
//! time anything writes the same destination ([`remove_stale_temps`]), or ignored: no reader
//! opens a dot-file.
//!
//! [`OutputLock`] is an advisory lock (`flock`) on a folder: the kernel drops it when the holder
//! exits, however it exits, so a `kill -9` never leaves a folder locked.

use anyhow::{bail, Context, Result};
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// The marker between a destination's name and the writer's pid in a temporary's name.
const TEMP_MARK: &str = ".tmp-";

/// A fresh temporary path next to `path`: `.NAME.tmp-PID-N`.
pub fn temp_for(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let n = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    path.with_file_name(format!(".{name}{TEMP_MARK}{}-{n}", std::process::id()))
}

/// The folder `path` is in (`.` for a bare name).
fn parent_of(path: &Path) -> &Path {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    }
}

/// Syncs a folder, so that a rename in it is on disk. Not every filesystem allows opening a
/// folder for this; where it does not, the rename is as durable as the filesystem makes it.
fn sync_dir(dir: &Path) {
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
}

/// Whether a process with this pid exists (on Unix; elsewhere every pid is taken as alive, so
/// nothing a running process might still write is removed).
fn pid_alive(pid: u32) -> bool {
    #[cfg(unix)]
    {
        if pid == std::process::id() {
            return true;
        }
        // Signal 0 checks existence only. EPERM: it exists, under another user.
        let r = unsafe { libc::kill(pid as libc::pid_t, 0) };
        r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
    }
    #[cfg(not(unix))]
    {
        let _ = pid;
        true
    }
}

/// Removes the temporaries in `dir` that processes no longer alive left behind, whatever file
/// they were for (a run names some outputs by step, so the next run may never write the same
/// name again). Returns how many were removed.
pub fn remove_stale_temps(dir: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut removed = 0;
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = temp_owner(&name) else {
            continue;
        };
        if !pid_alive(pid) && std::fs::remove_file(e.path()).is_ok() {
            removed += 1;
        }
    }
    removed
}

/// The pid in a temporary's name (`.NAME.tmp-PID-N`), or `None` for any other name.
fn temp_owner(name: &str) -> Option<u32> {
    let rest = name.strip_prefix('.')?;
    let (_, tail) = rest.rsplit_once(TEMP_MARK)?;
    let (pid, n) = tail.split_once('-')?;
    (!n.is_empty() && n.bytes().all(|b| b.is_ascii_digit())).then_some(())?;
    pid.parse().ok()
}

/// Syncs the finished temporary `tmp`, renames it over `path` and syncs the folder. On an
/// error the temporary is removed and `path` is as it was.
pub fn commit_temp(tmp: &Path, path: &Path) -> Result<()> {
    let r = (|| {
        File::open(tmp)
            .and_then(|f| f.sync_all())
            .with_context(|| format!("syncing {}", tmp.display()))?;
        std::fs::rename(tmp, path).with_context(|| format!("writing {}", path.display()))
    })();
    if r.is_err() {
        let _ = std::fs::remove_file(tmp);
    }
    r?;
    sync_dir(parent_of(path));
    remove_stale_temps(parent_of(path));
    Ok(())
}

/// Writes `bytes` to `path` atomically (see the module documentation), making its folder.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = AtomicFile::create(path)?;
    f.write_all(bytes)
        .with_context(|| format!("writing {}", f.tmp.display()))?;
    f.commit()
}

/// A file being written to a temporary, put in place by [`AtomicFile::commit`]. Dropped
/// without a commit (an error, a panic), it removes its temporary and leaves `path` as it was.
pub struct AtomicFile {
    file: Option<std::io::BufWriter<File>>,
    tmp: PathBuf,
    path: PathBuf,
}

impl AtomicFile {
    /// Starts writing `path` (its folder made).
    pub fn create(path: &Path) -> Result<AtomicFile> {
        let dir = parent_of(path);
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let tmp = temp_for(path);
        let file = File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        Ok(AtomicFile {
            file: Some(std::io::BufWriter::new(file)),
            tmp,
            path: path.to_path_buf(),
        })
    }

    /// Flushes, syncs and renames the file into place.
    pub fn commit(mut self) -> Result<()> {
        let file = self.file.take().expect("committed once");
        let file = file
            .into_inner()
            .map_err(|e| e.into_error())
            .with_context(|| format!("writing {}", self.tmp.display()))?;
        drop(file);
        commit_temp(&self.tmp, &self.path)
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.file.as_mut().expect("not committed").write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.file.as_mut().expect("not committed").flush()
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if self.file.take().is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// The name of the lock file [`OutputLock`] holds in a folder.
pub const LOCK_NAME: &str = ".tacfilm.lock";

/// Whether the folder `dir` holds nothing but (perhaps) an [`OutputLock`]'s file: an output
/// folder a command may start writing into.
pub fn is_empty_output(dir: &Path) -> Result<bool> {
    Ok(std::fs::read_dir(dir)
        .with_context(|| format!("{}: cannot list", dir.display()))?
        .flatten()
        .all(|e| e.file_name() == LOCK_NAME))
}

/// An exclusive advisory lock on an output folder, held until dropped or the process exits.
/// The lock file records who holds it (pid and command line), so a second writer can say so.
pub struct OutputLock {
    file: File,
    path: PathBuf,
}

impl Drop for OutputLock {
    /// Removes the lock file while still holding the lock (so the finished output holds no
    /// trace of it); the lock itself goes with the file handle.
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
        let _ = &self.file;
    }
}

impl OutputLock {
    /// Locks `dir` (made if missing) for `what` (e.g. `train`). Fails at once, naming the
    /// holder, when another process holds it.
    pub fn acquire(dir: &Path, what: &str) -> Result<OutputLock> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join(LOCK_NAME);
        // The holder removes the file when it is done; a process that opened it just before
        // then holds a lock on a file no longer there, so the lock only counts if the path
        // still names the file locked.
        for _ in 0..100 {
            let mut file = std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path)
                .with_context(|| format!("opening {}", path.display()))?;
            #[cfg(unix)]
            {
                use std::io::Read;
                use std::os::unix::fs::MetadataExt;
                use std::os::unix::io::AsRawFd;
                let r = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
                if r != 0 {
                    let err = std::io::Error::last_os_error();
                    if err.raw_os_error() == Some(libc::EWOULDBLOCK) {
                        let mut holder = String::new();
                        let _ = (&file).take(4096).read_to_string(&mut holder);
                        let holder = holder.trim();
                        bail!(
                            "{}: another process is writing here ({}); wait for it to finish \
                             or choose another output",
                            dir.display(),
                            if holder.is_empty() {
                                "holder unknown"
                            } else {
                                holder
                            }
                        );
                    }
                    return Err(err).with_context(|| format!("locking {}", path.display()));
                }
                let same = match (file.metadata(), std::fs::metadata(&path)) {
                    (Ok(a), Ok(b)) => a.ino() == b.ino() && a.dev() == b.dev(),
                    _ => false,
                };
                if !same {
                    continue;
                }
            }
            // The holder's description, for whoever finds the folder locked.
            let argv: Vec<String> = std::env::args().collect();
            let me = format!(
                "pid {}, tacfilm {what}: {}",
                std::process::id(),
                argv.join(" ")
            );
            file.set_len(0)
                .and_then(|_| {
                    use std::io::Seek;
                    file.seek(std::io::SeekFrom::Start(0))?;
                    file.write_all(me.as_bytes())?;
                    file.flush()
                })
                .with_context(|| format!("writing {}", path.display()))?;
            return Ok(OutputLock { file, path });
        }
        bail!("{}: could not take the lock", path.display())
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let p = std::env::temp_dir().join(format!("tacfilm-files-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        p
    }

    fn names(d: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn write_atomic_replaces_whole_and_leaves_no_temporary() {
        let d = dir("atomic");
        let p = d.join("out.json");
        write_atomic(&p, b"first").unwrap();
        write_atomic(&p, b"second").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        assert_eq!(names(&d), ["out.json"]);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn an_uncommitted_file_leaves_the_old_one() {
        let d = dir("drop");
        let p = d.join("w.safetensors");
        write_atomic(&p, b"old").unwrap();
        {
            let mut f = AtomicFile::create(&p).unwrap();
            f.write_all(b"half of the new").unwrap();
            // Dropped: an error or a panic mid-write.
        }
        assert_eq!(std::fs::read(&p).unwrap(), b"old");
        assert_eq!(names(&d), ["w.safetensors"]);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_dead_writers_temporary_is_removed_by_the_next_write() {
        let d = dir("stale");
        let p = d.join("model.safetensors");
        // A pid that cannot be alive (above the kernel's pid_max ceiling).
        let dead = d.join(".model.safetensors.tmp-4194399-0");
        std::fs::write(&dead, b"half").unwrap();
        // ... and one of a destination no longer written (outputs named by step).
        let dead_other = d.join(".head--2_checkpoint.safetensors.tmp-4194399-7");
        std::fs::write(&dead_other, b"half").unwrap();
        // A live writer's (this process's) temporary is left alone, and so is a file that
        // only looks a little like a temporary.
        let live = d.join(format!(".other.tmp-{}-0", std::process::id()));
        std::fs::write(&live, b"busy").unwrap();
        let user = d.join(".notes.tmp-draft");
        std::fs::write(&user, b"mine").unwrap();
        write_atomic(&p, b"whole").unwrap();
        assert!(!dead.exists() && !dead_other.exists());
        assert!(live.exists() && user.exists());
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_second_lock_names_the_holder() {
        let d = dir("lock");
        let first = OutputLock::acquire(&d, "train").unwrap();
        // flock locks belong to the open file description: a second open in this process
        // conflicts as another process's would.
        let e = OutputLock::acquire(&d, "train")
            .err()
            .expect("the folder is locked");
        let msg = format!("{e:#}");
        assert!(
            msg.contains(&format!("pid {}", std::process::id())),
            "{msg}"
        );
        assert!(msg.contains("another process is writing here"), "{msg}");
        drop(first);
        let again = OutputLock::acquire(&d, "train").unwrap();
        assert!(again.path().exists());
        drop(again);
        // Nothing left in the output once the holder is done.
        assert!(names(&d).is_empty(), "{:?}", names(&d));
        std::fs::remove_dir_all(&d).unwrap();
    }
}

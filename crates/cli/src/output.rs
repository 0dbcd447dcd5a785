//! Outputs that are all or nothing.
//!
//! Every file a command writes is first written to a temporary file in the target's own folder
//! (`.NAME.aniso-PID-K.tmp`, so the final rename never crosses a file system) and renamed into
//! place only by [`Outputs::commit`], after the whole command has succeeded. If anything fails
//! before, or the process unwinds, the temporary files (and any folder the run created) are
//! removed and whatever was at the targets before is untouched. Output folders (VTK series,
//! pictures) are staged as a whole: a temporary folder beside the target, whose files are moved in
//! on commit.
//!
//! Before anything runs, every output path is compared with every input and every other output
//! (canonical paths, and device and inode for existing files, so that symbolic and hard links are
//! seen through); an existing target that is not a regular file (a folder, a device such as
//! `/dev/full`, a pipe) is refused.
//!
//! For tests, `ANISO_PARTICLES_WRITE_LIMIT=N` makes every write fail once the run has written
//! `N` bytes in all, as a full disk would (ENOSPC).

use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Bytes written so far by this process (for the injected write limit).
static WRITTEN: AtomicU64 = AtomicU64::new(0);

fn write_limit() -> Option<u64> {
    std::env::var("ANISO_PARTICLES_WRITE_LIMIT").ok().and_then(|v| v.parse().ok())
}

/// A writer that fails with "no space left on device" past the injected limit.
pub struct Limited<W> {
    inner: W,
    limit: Option<u64>,
}

impl<W: Write> Write for Limited<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        if let Some(limit) = self.limit {
            let before = WRITTEN.fetch_add(buf.len() as u64, Ordering::Relaxed);
            if before + buf.len() as u64 > limit {
                return Err(io::Error::from_raw_os_error(28)); // ENOSPC
            }
        }
        self.inner.write_all(buf)?;
        Ok(buf.len())
    }
    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

/// A file writer that, every [`SYNC_AHEAD`] bytes, hands what it has written so far to a thread
/// of its own to sync, so that the disk writes a large file while its rest is formatted and the
/// last sync waits only for the tail (the output of a 10⁶-particle `derive`, 58 MB: the sync at
/// the end was 68 ms, the whole write 0.16 s; now 0.12 s). Small files start no thread.
struct SyncAhead {
    inner: io::BufWriter<std::fs::File>,
    since: usize,
    /// The syncing thread, started at the first [`SYNC_AHEAD`] bytes, and how to wake it.
    behind: Option<(std::sync::mpsc::Sender<()>, std::thread::JoinHandle<io::Result<()>>)>,
}

/// Bytes between two syncs of a [`SyncAhead`].
const SYNC_AHEAD: usize = 8 << 20;

impl SyncAhead {
    fn new(file: std::fs::File) -> Self {
        SyncAhead { inner: io::BufWriter::new(file), since: 0, behind: None }
    }

    /// Flushes and asks the thread to sync the file (wakes pending at once merge into one sync).
    fn sync_behind(&mut self) -> io::Result<()> {
        self.inner.flush()?;
        if self.behind.is_none() {
            let file = self.inner.get_ref().try_clone()?;
            let (tx, rx) = std::sync::mpsc::channel::<()>();
            let thread = std::thread::spawn(move || {
                while rx.recv().is_ok() {
                    while rx.try_recv().is_ok() {}
                    file.sync_data()?;
                }
                Ok(())
            });
            self.behind = Some((tx, thread));
        }
        if let Some((tx, _)) = &self.behind {
            // A thread that stopped on an error has dropped its end: `finish` reports the error.
            let _ = tx.send(());
        }
        Ok(())
    }

    /// Flushes, waits for the thread's syncs and syncs the whole file (data and metadata).
    fn finish(self) -> io::Result<()> {
        let file = self.inner.into_inner().map_err(io::IntoInnerError::into_error)?;
        if let Some((tx, thread)) = self.behind {
            drop(tx);
            thread.join().map_err(|_| io::Error::other("the thread syncing the file panicked"))??;
        }
        file.sync_all()
    }
}

impl Write for SyncAhead {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.inner.write_all(buf)?;
        self.since += buf.len();
        if self.since >= SYNC_AHEAD {
            self.since = 0;
            self.sync_behind()?;
        }
        Ok(buf.len())
    }
    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

/// What a path resolves to, for comparisons: its canonical form, and the file's identity when it
/// exists.
#[derive(Clone, Debug, PartialEq)]
struct Resolved {
    path: PathBuf,
    id: Option<(u64, u64)>,
}

fn identity(path: &Path) -> Option<(u64, u64)> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        std::fs::metadata(path).ok().map(|m| (m.dev(), m.ino()))
    }
    #[cfg(not(unix))]
    {
        let _ = path;
        None
    }
}

fn resolve(path: &Path) -> Result<Resolved, String> {
    if let Ok(c) = std::fs::canonicalize(path) {
        return Ok(Resolved { id: identity(&c), path: c });
    }
    // A file that does not exist yet: its folder must.
    let name = path.file_name().ok_or_else(|| format!("{}: not a file name", path.display()))?;
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let dir = std::fs::canonicalize(parent)
        .map_err(|e| format!("{}: the folder {} cannot be used: {e}", path.display(), parent.display()))?;
    Ok(Resolved { path: dir.join(name), id: None })
}

/// The outputs of one command run.
#[derive(Default)]
pub struct Outputs {
    inputs: Vec<(String, Resolved)>,
    targets: Vec<(String, Resolved)>,
    /// `(temporary, target)` files, in the order they were staged.
    staged: Vec<(PathBuf, PathBuf)>,
    /// `(temporary folder, target folder)`.
    folders: Vec<(PathBuf, PathBuf)>,
    counter: usize,
    committed: bool,
}

impl Outputs {
    /// No inputs or outputs yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Registers an input file (`label` names the option, e.g. `--points`).
    pub fn input(&mut self, label: &str, path: &Path) -> Result<(), String> {
        let r = resolve(path)?;
        self.inputs.push((label.to_string(), r));
        Ok(())
    }

    fn check_new(&self, label: &str, path: &Path, r: &Resolved) -> Result<(), String> {
        let same = |a: &Resolved| a.path == r.path || (a.id.is_some() && a.id == r.id);
        if let Some((l, _)) = self.inputs.iter().find(|(_, a)| same(a)) {
            return Err(format!(
                "{label} {} is the same file as the input {l}: refusing to overwrite an input (nothing was written)",
                path.display()
            ));
        }
        if let Some((l, _)) = self.targets.iter().find(|(_, a)| same(a)) {
            return Err(format!("{label} {} is the same path as {l}: give every output its own path", path.display()));
        }
        Ok(())
    }

    /// Registers an output file: refused if it coincides with an input or another output, or
    /// exists and is not a regular file.
    pub fn output(&mut self, label: &str, path: &Path) -> Result<(), String> {
        let r = resolve(path)?;
        if let Ok(m) = std::fs::metadata(&r.path)
            && !m.is_file()
        {
            return Err(format!("{label} {} exists and is not a regular file", path.display()));
        }
        self.check_new(label, path, &r)?;
        self.targets.push((label.to_string(), r));
        Ok(())
    }

    /// Registers an output folder (created on commit if missing): refused if it is an input or an
    /// output file, or exists and is not a folder.
    pub fn output_folder(&mut self, label: &str, dir: &Path) -> Result<(), String> {
        if let Ok(m) = std::fs::metadata(dir)
            && !m.is_dir()
        {
            return Err(format!("{label} {} exists and is not a folder", dir.display()));
        }
        let r = resolve(dir)?;
        self.check_new(label, dir, &r)?;
        self.targets.push((label.to_string(), r));
        Ok(())
    }

    fn temp_name(&mut self, target: &Path) -> PathBuf {
        self.counter += 1;
        let name = target.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
        let dir = target.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        dir.join(format!(".{name}.aniso-{}-{}.tmp", std::process::id(), self.counter))
    }

    /// Writes a registered output file's content to its temporary file through `write`.
    pub fn write_file(
        &mut self,
        target: &Path,
        write: impl FnOnce(&mut dyn Write) -> Result<(), String>,
    ) -> Result<(), String> {
        let tmp = self.temp_name(target);
        let cannot = |e: &dyn std::fmt::Display| format!("cannot write {}: {e}", target.display());
        let file = std::fs::File::create(&tmp).map_err(|e| cannot(&e))?;
        self.staged.push((tmp.clone(), target.to_path_buf()));
        let mut w = Limited { inner: SyncAhead::new(file), limit: write_limit() };
        write(&mut w).map_err(|e| cannot(&e))?;
        w.inner.finish().map_err(|e| cannot(&e))
    }

    /// A temporary folder standing in for the registered output folder `target` until commit.
    pub fn stage_folder(&mut self, target: &Path) -> Result<PathBuf, String> {
        let parent = target.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        if !parent.is_dir() {
            return Err(format!("cannot create {}: the folder {} does not exist", target.display(), parent.display()));
        }
        let tmp = self.temp_name(target);
        std::fs::create_dir(&tmp).map_err(|e| format!("cannot create {}: {e}", target.display()))?;
        self.folders.push((tmp.clone(), target.to_path_buf()));
        Ok(tmp)
    }

    /// Moves every staged file and folder into place.
    pub fn commit(mut self) -> Result<Vec<PathBuf>, String> {
        let mut written = Vec::new();
        for (tmp, target) in std::mem::take(&mut self.staged) {
            std::fs::rename(&tmp, &target).map_err(|e| format!("cannot write {}: {e}", target.display()))?;
            written.push(target);
        }
        for (tmp, target) in std::mem::take(&mut self.folders) {
            let created = !target.exists();
            if created {
                std::fs::create_dir_all(&target).map_err(|e| format!("cannot create {}: {e}", target.display()))?;
            }
            let entries = std::fs::read_dir(&tmp).map_err(|e| format!("cannot read {}: {e}", tmp.display()))?;
            for entry in entries {
                let entry = entry.map_err(|e| format!("cannot read {}: {e}", tmp.display()))?;
                let to = target.join(entry.file_name());
                std::fs::rename(entry.path(), &to).map_err(|e| format!("cannot write {}: {e}", to.display()))?;
                written.push(to);
            }
            let _ = std::fs::remove_dir(&tmp);
        }
        self.committed = true;
        Ok(written)
    }
}

impl Drop for Outputs {
    fn drop(&mut self) {
        if self.committed {
            return;
        }
        for (tmp, _) in &self.staged {
            let _ = std::fs::remove_file(tmp);
        }
        for (tmp, _) in &self.folders {
            let _ = std::fs::remove_dir_all(tmp);
        }
    }
}

/// Fault injection for this process's tests: the limit counter starts again.
#[cfg(test)]
pub fn reset_written() {
    WRITTEN.store(0, Ordering::Relaxed);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("aniso-out-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn nothing_remains_of_a_failed_run_and_the_old_file_survives() {
        let d = dir("fail");
        let target = d.join("o.csv");
        std::fs::write(&target, "old").unwrap();
        {
            let mut o = Outputs::new();
            o.output("--out", &target).unwrap();
            o.write_file(&target, |w: &mut dyn Write| w.write_all(b"new").map_err(|e| e.to_string())).unwrap();
            // Dropped without commit: the run failed later.
        }
        assert_eq!(std::fs::read_to_string(&target).unwrap(), "old");
        assert_eq!(std::fs::read_dir(&d).unwrap().count(), 1, "a temporary file was left behind");
    }

    #[test]
    fn commit_moves_files_and_folders_into_place() {
        let d = dir("commit");
        let (f, v) = (d.join("r.json"), d.join("series"));
        let mut o = Outputs::new();
        o.output("--report", &f).unwrap();
        o.output_folder("--vtk-dir", &v).unwrap();
        o.write_file(&f, |w: &mut dyn Write| w.write_all(b"{}").map_err(|e| e.to_string())).unwrap();
        let tmp = o.stage_folder(&v).unwrap();
        std::fs::write(tmp.join("a.vtp"), "x").unwrap();
        let written = o.commit().unwrap();
        assert_eq!(written.len(), 2);
        assert_eq!(std::fs::read_to_string(&f).unwrap(), "{}");
        assert_eq!(std::fs::read_to_string(v.join("a.vtp")).unwrap(), "x");
        assert_eq!(std::fs::read_dir(&d).unwrap().count(), 2);
    }

    #[test]
    fn coinciding_paths_are_refused() {
        let d = dir("same");
        let input = d.join("p.csv");
        std::fs::write(&input, "x,y\n").unwrap();
        let link = d.join("link.csv");
        #[cfg(unix)]
        std::os::unix::fs::symlink(&input, &link).unwrap();
        let mut o = Outputs::new();
        o.input("--points", &input).unwrap();
        assert!(o.output("--out", &input).unwrap_err().contains("input --points"));
        #[cfg(unix)]
        assert!(o.output("--out", &link).unwrap_err().contains("input --points"));
        let dotted = d.join(".").join("p.csv");
        assert!(o.output("--report", &dotted).is_err());
        o.output("--out", &d.join("o.csv")).unwrap();
        assert!(o.output("--report", &d.join("o.csv")).unwrap_err().contains("--out"));
        assert!(o.output("--out", Path::new("/dev/null")).unwrap_err().contains("not a regular file"));
        assert!(o.output("--out", &d.join("missing").join("o.csv")).unwrap_err().contains("cannot be used"));
    }

    /// A file of several sync intervals (the syncing thread started, woken in writes of every
    /// size, from single bytes to more than an interval at once) is written whole and in order;
    /// one that fails after the thread started leaves nothing, and the old file survives.
    #[test]
    fn large_files_synced_as_they_are_written_arrive_whole() {
        let d = dir("large");
        let target = d.join("big.csv");
        std::fs::write(&target, "old").unwrap();
        let byte = |i: usize| (i.wrapping_mul(2_654_435_761) >> 7) as u8;
        let total = 3 * SYNC_AHEAD + 12_345;
        let sizes = [1, 7, 4096, 1 << 20, SYNC_AHEAD + 3];
        let write_all = |w: &mut dyn Write, stop: usize| -> Result<(), String> {
            let (mut at, mut k) = (0, 0);
            while at < total {
                if at >= stop {
                    return Err("the run failed while writing".into());
                }
                let len = sizes[k % sizes.len()].min(total - at);
                let chunk: Vec<u8> = (at..at + len).map(byte).collect();
                w.write_all(&chunk).map_err(|e| e.to_string())?;
                (at, k) = (at + len, k + 1);
            }
            Ok(())
        };
        {
            let mut o = Outputs::new();
            o.output("--out", &target).unwrap();
            let r = o.write_file(&target, |w| write_all(w, 2 * SYNC_AHEAD));
            assert!(r.unwrap_err().contains("failed while writing"));
        }
        assert_eq!(std::fs::read_to_string(&target).unwrap(), "old");
        assert_eq!(std::fs::read_dir(&d).unwrap().count(), 1, "a temporary file was left behind");
        let mut o = Outputs::new();
        o.output("--out", &target).unwrap();
        o.write_file(&target, |w| write_all(w, usize::MAX)).unwrap();
        o.commit().unwrap();
        let back = std::fs::read(&target).unwrap();
        assert_eq!(back.len(), total);
        assert!(back.iter().enumerate().all(|(i, &b)| b == byte(i)), "the bytes differ from those written");
    }

    #[test]
    fn an_injected_full_disk_fails_the_write_and_leaves_nothing() {
        let d = dir("full");
        let target = d.join("big.csv");
        let mut o = Outputs::new();
        o.output("--out", &target).unwrap();
        reset_written();
        let r = o.write_file(&target, |w: &mut dyn Write| {
            let mut l = Limited { inner: w, limit: Some(1000) };
            for _ in 0..100 {
                l.write_all(&[b'1'; 64]).map_err(|e| e.to_string())?;
            }
            Ok(())
        });
        assert!(r.unwrap_err().contains("No space left"), "the write must fail like a full disk");
        drop(o);
        assert!(!target.exists());
        assert_eq!(std::fs::read_dir(&d).unwrap().count(), 0);
    }
}

//! Checkpoint files of learning loops: `pilcod experiment --checkpoint FILE`
//! and the study's per-run `runs/<run>.checkpoint.json`.
//!
//! A file holds `{format, identity, elapsed_s, extra, state}`: the
//! [`LoopCheckpoint`] of the core (the report so far, the policy, the
//! plant's random state), what the run is (`identity`: every setting that
//! changes its numbers, so a checkpoint is never resumed under other
//! settings), the wall time spent in earlier sittings and whatever the
//! caller keeps beside the loop (`extra`, e.g. a study's per-iteration
//! prediction timings). It is written atomically (temporary file, fsync,
//! rename) after every iteration, so a killed process leaves the last
//! finished iteration's file, whole. JSON with exact float round trips
//! (`serde_json`'s `float_roundtrip`): a resumed run continues bit for bit.

use std::path::Path;

use anyhow::{Context, bail};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::core::pilco::LoopCheckpoint;

/// Version of the checkpoint files.
pub const FORMAT: u32 = 1;

/// A checkpoint as read back.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Loaded<I, E> {
    pub format: u32,
    pub identity: I,
    /// Wall seconds spent on the run in all earlier sittings.
    pub elapsed_s: f64,
    pub extra: E,
    pub state: LoopCheckpoint,
}

#[derive(Serialize)]
struct Saved<'a, I, E> {
    format: u32,
    identity: &'a I,
    elapsed_s: f64,
    extra: &'a E,
    state: &'a LoopCheckpoint,
}

/// The checkpoint as JSON text (what [`save`] writes, and what the server
/// stores for an experiment job).
pub fn to_json<I: Serialize, E: Serialize>(
    identity: &I,
    elapsed_s: f64,
    extra: &E,
    state: &LoopCheckpoint,
) -> anyhow::Result<String> {
    serde_json::to_string(&Saved {
        format: FORMAT,
        identity,
        elapsed_s,
        extra,
        state,
    })
    .context("serialising the checkpoint")
}

/// Parses [`to_json`]'s text; an error if it is not a checkpoint of this
/// format or belongs to another run (`identity` differs).
pub fn from_json<I, E>(text: &str, identity: &I) -> anyhow::Result<Loaded<I, E>>
where
    I: DeserializeOwned + PartialEq + std::fmt::Debug,
    E: DeserializeOwned,
{
    let loaded: Loaded<I, E> = serde_json::from_str(text).context("parsing the checkpoint")?;
    if loaded.format != FORMAT {
        bail!(
            "a checkpoint of format {}, this binary reads format {FORMAT}",
            loaded.format
        );
    }
    if &loaded.identity != identity {
        bail!(
            "the checkpoint of another run ({:?}; this run is {:?})",
            loaded.identity,
            identity
        );
    }
    Ok(loaded)
}

/// The folder a checkpoint file is written into.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Folder {
    /// The caller's own: it must exist (`pilcod experiment --checkpoint`
    /// into a missing folder is an error).
    Own,
    /// One that other writers may prune: a study's runs share
    /// `checkpoints/`, and a finishing run job removes it once empty
    /// (`jobs::studies::remove_checkpoint`), which can fall between another
    /// run's `create_dir_all` and its write. So the folder is made again
    /// before each attempt and a write that finds it gone is retried (up to
    /// 8 times; once the temporary file stands in the folder it is not
    /// empty, so it stays).
    Shared,
}

/// Writes a checkpoint file atomically into `folder`.
pub fn save<I: Serialize, E: Serialize>(
    path: &Path,
    folder: Folder,
    identity: &I,
    elapsed_s: f64,
    extra: &E,
    state: &LoopCheckpoint,
) -> anyhow::Result<()> {
    write(
        path,
        folder,
        to_json(identity, elapsed_s, extra, state)?.as_bytes(),
    )
}

/// The one write path of [`save`]: [`write_atomic`], retried as
/// [`Folder::Shared`] says.
fn write(path: &Path, folder: Folder, bytes: &[u8]) -> anyhow::Result<()> {
    match folder {
        Folder::Own => write_atomic(path, bytes),
        Folder::Shared => write_in_shared_folder(path, bytes),
    }
}

/// [`write_atomic`], the folder made again before each attempt and the
/// write retried if the folder vanished ([`Folder::Shared`]).
fn write_in_shared_folder(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut attempt = 0;
    loop {
        // Making the folder races the pruning too (its parent can go
        // between the two levels `create_dir_all` makes): retried alike.
        let written = std::fs::create_dir_all(dir)
            .with_context(|| format!("creating {}", dir.display()))
            .and_then(|()| write_atomic(path, bytes));
        match written {
            Err(e) if attempt < 8 && folder_vanished(&e) => attempt += 1,
            other => return other,
        }
    }
}

/// Whether a failed write found its folder gone (an `io::Error` NotFound).
fn folder_vanished(e: &anyhow::Error) -> bool {
    e.chain()
        .filter_map(|c| c.downcast_ref::<std::io::Error>())
        .any(|io| io.kind() == std::io::ErrorKind::NotFound)
}

/// Reads a checkpoint file if there is one; an error if it cannot be read
/// or belongs to another run (`identity` differs): remove it or use another
/// path.
pub fn load<I, E>(path: &Path, identity: &I) -> anyhow::Result<Option<Loaded<I, E>>>
where
    I: DeserializeOwned + PartialEq + std::fmt::Debug,
    E: DeserializeOwned,
{
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    from_json(&text, identity)
        .map(Some)
        .with_context(|| format!("{} cannot be resumed", path.display()))
}

/// Writes `bytes` to `path` atomically: a temporary file in the same
/// directory, synced, then renamed over `path`.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    use std::io::Write;
    let dir = path.parent().unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(
        ".{name}.tmp-{}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    {
        let mut f =
            std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs `writer` as two study runs that share `checkpoints/`: each
    /// writes its checkpoint, reads it back, then removes it and the folders
    /// once empty, as a finishing run job does
    /// (`jobs::studies::remove_checkpoint`). The first error, if any.
    fn two_runs_pruning(writer: fn(&Path, &[u8]) -> anyhow::Result<()>) -> Option<String> {
        let root = tempfile::tempdir().unwrap();
        let dir = root.path().join("study").join("checkpoints");
        let run = |name: &'static str| {
            let dir = dir.clone();
            move || -> Option<String> {
                let path = dir.join(name);
                for i in 0..300 {
                    if let Err(e) = writer(&path, i.to_string().as_bytes()) {
                        return Some(format!("{e:#}"));
                    }
                    assert_eq!(std::fs::read_to_string(&path).unwrap(), i.to_string());
                    std::fs::remove_file(&path).unwrap();
                    let _ = std::fs::remove_dir(&dir);
                    let _ = std::fs::remove_dir(dir.parent().unwrap());
                }
                None
            }
        };
        let a = std::thread::spawn(run("a.json"));
        let b = std::thread::spawn(run("b.json"));
        let (a, b) = (a.join().unwrap(), b.join().unwrap());
        a.or(b)
    }

    /// Every write succeeds although the shared folder keeps vanishing
    /// under it (the race that failed a run of `tests/api/studies.rs`'s
    /// end-to-end study: "creating …/checkpoints/.standard-none-seed2.json.tmp…:
    /// No such file or directory"). Five trials: the pattern before it
    /// (the folder made, then `write_atomic`) failed 2 of 5 here.
    #[test]
    fn writes_survive_a_folder_pruned_by_other_runs() {
        for _ in 0..5 {
            assert_eq!(two_runs_pruning(write_in_shared_folder), None);
        }
    }

    /// A file of the caller's own folder is not written into a folder that
    /// is missing (`pilcod experiment --checkpoint` there is an error); a
    /// shared one is made.
    #[test]
    fn only_a_shared_folder_is_made() {
        let root = tempfile::tempdir().unwrap();
        let path = root.path().join("missing").join("run.json");
        let e = write(&path, Folder::Own, b"1").unwrap_err();
        assert!(folder_vanished(&e), "{e:#}");
        assert!(!path.parent().unwrap().exists());
        write(&path, Folder::Shared, b"2").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "2");
    }
}

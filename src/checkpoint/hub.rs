//! Hugging Face repo ids as checkpoint arguments: `org/name` or `org/name@revision`, found in
//! the local hub cache (the layout `huggingface_hub` and `hf-hub` write) and never downloaded.
//!
//! The cache is `$HF_HUB_CACHE`, else `$HF_HOME/hub`, else `$XDG_CACHE_HOME/huggingface/hub`,
//! else `~/.cache/huggingface/hub`. A model lives in `models--{org}--{name}/`: `refs/{revision}`
//! holds a commit hash and `snapshots/{commit}/` the files, links into `blobs/` (which the
//! loader accepts as the checkpoint's own files).

use anyhow::{anyhow, bail, Context, Result};
use std::path::{Path, PathBuf};

/// Longest `refs/*` file read: a commit hash and a newline.
const MAX_REF_BYTES: u64 = 256;

/// The hub cache directory and the variable it came from (for error lines).
#[derive(Clone, Debug, PartialEq)]
pub struct Cache {
    pub dir: PathBuf,
    pub from: &'static str,
}

impl Cache {
    /// As `huggingface_hub` finds it. `None` with none of the variables set.
    pub fn from_env() -> Option<Cache> {
        let var = |k: &str| {
            std::env::var_os(k)
                .filter(|v| !v.is_empty())
                .map(PathBuf::from)
        };
        if let Some(d) = var("HF_HUB_CACHE") {
            return Some(Cache {
                dir: d,
                from: "$HF_HUB_CACHE",
            });
        }
        if let Some(d) = var("HF_HOME") {
            return Some(Cache {
                dir: d.join("hub"),
                from: "$HF_HOME/hub",
            });
        }
        if let Some(d) = var("XDG_CACHE_HOME") {
            return Some(Cache {
                dir: d.join("huggingface").join("hub"),
                from: "$XDG_CACHE_HOME/huggingface/hub",
            });
        }
        var("HOME").map(|d| Cache {
            dir: d.join(".cache").join("huggingface").join("hub"),
            from: "~/.cache/huggingface/hub",
        })
    }
}

/// `org/name@revision`, split.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RepoId {
    pub org: String,
    pub name: String,
    pub revision: Option<String>,
}

impl RepoId {
    /// A repo id as the hub allows them (letters, digits, `-`, `_`, `.`; no `--` or `..`, and
    /// neither end a `-` or `.`), with an optional `@revision` (a branch, tag or commit).
    /// Anything else is not a repo id.
    pub fn parse(s: &str) -> Option<RepoId> {
        let (id, revision) = match s.split_once('@') {
            Some((id, rev)) => (id, Some(rev)),
            None => (s, None),
        };
        let (org, name) = id.split_once('/')?;
        let part = |p: &str| {
            (1..=96).contains(&p.len())
                && p.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b"-_.".contains(&b))
                && !p.contains("--")
                && !p.contains("..")
                && !p.starts_with(['-', '.'])
                && !p.ends_with(['-', '.'])
        };
        if !part(org) || !part(name) {
            return None;
        }
        if let Some(rev) = revision {
            // Branch names may hold `/` (`refs/pr/1`); none may climb out of `refs/`.
            let ok = (1..=256).contains(&rev.len())
                && rev
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b"-_./".contains(&b))
                && rev
                    .split('/')
                    .all(|c| !c.is_empty() && c != "." && c != "..");
            if !ok {
                return None;
            }
        }
        Some(RepoId {
            org: org.to_string(),
            name: name.to_string(),
            revision: revision.map(String::from),
        })
    }

    fn id(&self) -> String {
        format!("{}/{}", self.org, self.name)
    }

    /// The snapshot directory of this id in `cache`, or an error naming what is missing there.
    pub fn snapshot(&self, cache: &Cache) -> Result<PathBuf> {
        let id = self.id();
        let repo = cache
            .dir
            .join(format!("models--{}--{}", self.org, self.name));
        if !repo.is_dir() {
            bail!(
                "{id} is neither a path nor a model in the Hugging Face cache {} ({}): there is \
                 no {}; download it first (huggingface-cli download {id}), tacfilm reads the \
                 cache only",
                cache.dir.display(),
                cache.from,
                repo.display()
            );
        }
        let rev = self.revision.as_deref().unwrap_or("main");
        let snapshots = repo.join("snapshots");
        // A full commit hash names its snapshot directly.
        if is_commit(rev) && snapshots.join(rev).is_dir() {
            return Ok(snapshots.join(rev));
        }
        let ref_path = repo.join("refs").join(rev);
        if std::fs::symlink_metadata(&ref_path).is_err() {
            bail!(
                "{id}: revision {rev:?} is not in the Hugging Face cache {}: no {} (cached refs: \
                 {})",
                cache.dir.display(),
                ref_path.display(),
                cached_refs(&repo.join("refs"))
            );
        }
        super::check_regular_file(&ref_path, MAX_REF_BYTES)?;
        let commit = std::fs::read_to_string(&ref_path)
            .with_context(|| format!("reading {}", ref_path.display()))?;
        let commit = commit.trim();
        if !is_commit(commit) {
            bail!(
                "{}: {:?} is not a commit hash",
                ref_path.display(),
                commit.chars().take(80).collect::<String>()
            );
        }
        let dir = snapshots.join(commit);
        if !dir.is_dir() {
            bail!(
                "{id}@{rev}: {} names commit {commit}, whose snapshot {} is not in the cache",
                ref_path.display(),
                dir.display()
            );
        }
        Ok(dir)
    }
}

/// A git commit hash as the hub writes it: 40 lowercase hex digits (64 for SHA-256 repos).
fn is_commit(s: &str) -> bool {
    matches!(s.len(), 40 | 64) && s.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}

/// The names under `refs/`, for an error line.
fn cached_refs(dir: &Path) -> String {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| e.file_name().to_str().map(String::from))
        .collect();
    names.sort();
    if names.is_empty() {
        "none".into()
    } else {
        names.join(", ")
    }
}

/// A checkpoint argument as a directory: a path that exists on disk is used as it is (it wins
/// over a repo id of the same spelling); otherwise a repo id is looked up in the local hub
/// cache. Anything else is returned unchanged for the loader to refuse.
pub fn resolve(arg: &Path) -> Result<PathBuf> {
    if std::fs::symlink_metadata(arg).is_ok() {
        return Ok(arg.to_path_buf());
    }
    let Some(id) = arg.to_str().and_then(RepoId::parse) else {
        return Ok(arg.to_path_buf());
    };
    let cache = Cache::from_env().ok_or_else(|| {
        anyhow!(
            "{} is neither a path nor a model in the Hugging Face cache: no cache directory \
             (none of HF_HUB_CACHE, HF_HOME, XDG_CACHE_HOME, HOME is set)",
            id.id()
        )
    })?;
    id.snapshot(&cache)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn repo_ids_parse_as_the_hub_allows_them() {
        let r = RepoId::parse("moojink/openvla-7b-oft-finetuned-libero-spatial").unwrap();
        assert_eq!(
            (r.org.as_str(), r.name.as_str(), r.revision),
            ("moojink", "openvla-7b-oft-finetuned-libero-spatial", None)
        );
        let r = RepoId::parse("org/name.v2@refs/pr/3").unwrap();
        assert_eq!(r.revision.as_deref(), Some("refs/pr/3"));
        for bad in [
            "name",
            "a/b/c",
            "/abs/path",
            "./rel",
            "../x/y",
            "org/",
            "/name",
            "org/na--me",
            "org/na..me",
            "org/-name",
            "org/name.",
            "org/na me",
            "org/name@",
            "org/name@../../etc",
            "org/name@a//b",
            "ckpts/run 3",
        ] {
            assert_eq!(RepoId::parse(bad), None, "{bad}");
        }
    }

    #[test]
    fn commit_hashes_are_full_lowercase_hex() {
        assert!(is_commit(&"a".repeat(40)));
        assert!(is_commit(&"0123456789abcdef".repeat(4)));
        assert!(!is_commit(&"A".repeat(40)));
        assert!(!is_commit("abc123"));
        assert!(!is_commit(&format!("../{}", "a".repeat(37))));
    }
}

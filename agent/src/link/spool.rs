//! The durable on-disk spool: every finished site (its JPEGs and a manifest with their hashes)
//! is written, fsynced and renamed into place before any upload, and deleted only once the server
//! has confirmed it. A job's resume state (lease, what the smart stack learned, where to go next)
//! lives beside its sites.

use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

use bloodscan_protocol::StackDiagnostics;
use bloodscan_protocol::api::{ImageRef, Lease, StackUpload};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use bloodscan_microscope::procedures::scan::KeptSite;
use bloodscan_microscope::procedures::smart_stack::SiteMemory;

/// A spooled site, as it will be uploaded (the attempt is added at upload time: a site spooled by
/// one attempt is sent by whichever attempt holds the lease then).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Site index in snake order.
    pub site_index: u32,
    /// Site position, steps.
    pub x_steps: i64,
    /// Site position, steps.
    pub y_steps: i64,
    /// The focus procedure's record.
    pub diagnostics: StackDiagnostics,
    /// The images kept, each stored as `<sha256>.jpg` beside the manifest.
    pub images: Vec<ImageRef>,
}

impl Manifest {
    /// The upload for `attempt`.
    pub fn upload(&self, attempt: u32) -> StackUpload {
        StackUpload {
            attempt,
            site_index: self.site_index,
            x_steps: self.x_steps,
            y_steps: self.y_steps,
            diagnostics: self.diagnostics.clone(),
            images: self.images.clone(),
        }
    }
}

/// Where a scan stands, persisted after every site so a restarted agent resumes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResumeState {
    /// The latest lease held.
    pub lease: Lease,
    /// Sites finished (spooled) in this agent's lives.
    pub spooled_sites: Vec<u32>,
    /// Where the next site's focus search centres, steps.
    pub next_z_steps: i64,
    /// What the smart stack learned.
    pub memory: SiteMemory,
}

/// A site waiting in the spool.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct Entry {
    /// Its site index.
    pub site_index: u32,
    /// Its directory.
    pub dir: PathBuf,
}

/// The spool under one directory.
#[derive(Debug, Clone)]
pub struct Spool {
    root: PathBuf,
}

fn sync_dir(dir: &Path) -> io::Result<()> {
    File::open(dir)?.sync_all()
}

/// Writes `bytes` to `path` and fsyncs it.
fn write_synced(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let mut file = File::create(path)?;
    file.write_all(bytes)?;
    file.sync_all()
}

/// Replaces `path` atomically: a crash leaves the old or the new file, never half of one.
fn replace_synced(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let tmp = path.with_extension("tmp");
    write_synced(&tmp, bytes)?;
    fs::rename(&tmp, path)?;
    sync_dir(path.parent().unwrap_or(Path::new(".")))
}

/// Where sites the server refused for good are kept, under the spool's root.
const REFUSED: &str = ".refused";

fn site_dir_name(site_index: u32) -> String {
    format!("site-{site_index:06}")
}

impl Spool {
    /// Opens the spool, creating it, and removes sites whose writing a crash interrupted.
    pub fn open(root: PathBuf) -> io::Result<Spool> {
        fs::create_dir_all(&root)?;
        for job in fs::read_dir(&root)? {
            let job = job?.path();
            if !job.is_dir() || job.ends_with(REFUSED) {
                continue;
            }
            for entry in fs::read_dir(&job)? {
                let path = entry?.path();
                let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
                if name.starts_with(".tmp-") {
                    fs::remove_dir_all(&path)?;
                }
            }
        }
        Ok(Spool { root })
    }

    /// The spool's directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    fn job_dir(&self, job_id: &str) -> PathBuf {
        self.root.join(job_id)
    }

    /// Writes a finished site durably: files fsynced, then the directory renamed into place and
    /// its parent fsynced. Kept images the diagnostics do not list are left out. Returns the
    /// manifest written.
    pub fn put_site(&self, job_id: &str, site: &KeptSite) -> io::Result<Manifest> {
        let site_index = site.index;
        let job_dir = self.job_dir(job_id);
        fs::create_dir_all(&job_dir)?;
        let name = site_dir_name(site_index);
        let tmp = job_dir.join(format!(".tmp-{name}"));
        if tmp.exists() {
            fs::remove_dir_all(&tmp)?;
        }
        fs::create_dir(&tmp)?;
        let mut refs = Vec::with_capacity(site.images.len());
        for image in &site.images {
            let sha256 = hex::encode(Sha256::digest(&image.jpeg));
            write_synced(&tmp.join(format!("{sha256}.jpg")), &image.jpeg)?;
            refs.push(ImageRef {
                sha256,
                record_index: image.record_index,
                z_steps: image.z_steps,
            });
        }
        let manifest = Manifest {
            site_index,
            x_steps: site.position.x_steps,
            y_steps: site.position.y_steps,
            diagnostics: site.diagnostics.clone(),
            images: refs,
        };
        let json = serde_json::to_vec(&manifest).map_err(io::Error::other)?;
        write_synced(&tmp.join("manifest.json"), &json)?;
        sync_dir(&tmp)?;
        let target = job_dir.join(&name);
        if target.exists() {
            // The same site spooled again (an attempt that redid it): the newer one wins.
            fs::remove_dir_all(&target)?;
        }
        fs::rename(&tmp, &target)?;
        sync_dir(&job_dir)?;
        Ok(manifest)
    }

    /// Sites of a job waiting for upload, in site order.
    pub fn pending(&self, job_id: &str) -> io::Result<Vec<Entry>> {
        let dir = self.job_dir(job_id);
        if !dir.exists() {
            return Ok(Vec::new());
        }
        let mut entries = Vec::new();
        for entry in fs::read_dir(&dir)? {
            let path = entry?.path();
            let index = path
                .file_name()
                .and_then(|n| n.to_str())
                .and_then(|n| n.strip_prefix("site-"))
                .and_then(|n| n.parse::<u32>().ok());
            if let Some(site_index) = index {
                entries.push(Entry {
                    site_index,
                    dir: path,
                });
            }
        }
        entries.sort();
        Ok(entries)
    }

    /// Reads a spooled site: its manifest and each image's bytes, checked against its hash.
    pub fn load(&self, entry: &Entry) -> io::Result<(Manifest, Vec<Vec<u8>>)> {
        let manifest: Manifest =
            serde_json::from_slice(&fs::read(entry.dir.join("manifest.json"))?)
                .map_err(io::Error::other)?;
        let mut images = Vec::with_capacity(manifest.images.len());
        for image in &manifest.images {
            let bytes = fs::read(entry.dir.join(format!("{}.jpg", image.sha256)))?;
            if hex::encode(Sha256::digest(&bytes)) != image.sha256 {
                return Err(io::Error::new(
                    io::ErrorKind::InvalidData,
                    format!("{} in {} is corrupt", image.sha256, entry.dir.display()),
                ));
            }
            images.push(bytes);
        }
        Ok((manifest, images))
    }

    /// Deletes a site the server has confirmed.
    pub fn remove(&self, entry: &Entry) -> io::Result<()> {
        fs::remove_dir_all(&entry.dir)?;
        sync_dir(entry.dir.parent().unwrap_or(&self.root))
    }

    /// Moves a site the server refused for good out of the upload queue into
    /// `.refused/<job>/`, kept for a person to look at (it is never sent again by itself).
    pub fn set_aside(&self, job_id: &str, entry: &Entry, reason: &str) -> io::Result<PathBuf> {
        let dir = self.root.join(REFUSED).join(job_id);
        fs::create_dir_all(&dir)?;
        let target = dir.join(site_dir_name(entry.site_index));
        if target.exists() {
            fs::remove_dir_all(&target)?;
        }
        fs::rename(&entry.dir, &target)?;
        write_synced(&target.join("refused.txt"), reason.as_bytes())?;
        sync_dir(&dir)?;
        sync_dir(entry.dir.parent().unwrap_or(&self.root))?;
        Ok(target)
    }

    /// Saves a job's resume state atomically.
    pub fn save_state(&self, state: &ResumeState) -> io::Result<()> {
        let dir = self.job_dir(&state.lease.job_id);
        fs::create_dir_all(&dir)?;
        let json = serde_json::to_vec_pretty(state).map_err(io::Error::other)?;
        replace_synced(&dir.join("job.json"), &json)
    }

    /// A job's resume state, if an earlier life saved one.
    pub fn load_state(&self, job_id: &str) -> io::Result<Option<ResumeState>> {
        let path = self.job_dir(job_id).join("job.json");
        match fs::read(&path) {
            Ok(bytes) => serde_json::from_slice(&bytes)
                .map(Some)
                .map_err(io::Error::other),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// Jobs with anything spooled or saved (from earlier lives), by id.
    pub fn jobs(&self) -> io::Result<Vec<String>> {
        let mut jobs = Vec::new();
        for entry in fs::read_dir(&self.root)? {
            let path = entry?.path();
            if path.is_dir()
                && let Some(name) = path.file_name().and_then(|n| n.to_str())
                && name != REFUSED
            {
                jobs.push(name.to_owned());
            }
        }
        jobs.sort();
        Ok(jobs)
    }

    /// Forgets a job once it is finished and everything is confirmed (or it was cancelled).
    pub fn forget(&self, job_id: &str) -> io::Result<()> {
        let dir = self.job_dir(job_id);
        if dir.exists() {
            fs::remove_dir_all(&dir)?;
            sync_dir(&self.root)?;
        }
        Ok(())
    }

    /// Free space where the spool lives, bytes.
    pub fn available_bytes(&self) -> io::Result<u64> {
        fs4::available_space(&self.root)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn a_site_set_aside_leaves_the_queue_and_the_job_list_but_not_the_disk() {
        let root = std::env::temp_dir().join(format!(
            "bloodscan-spool-aside-{}-{}",
            std::process::id(),
            rand::random::<u64>()
        ));
        let spool = Spool::open(root.clone()).unwrap();
        let site = root.join("job-1").join(site_dir_name(4));
        fs::create_dir_all(&site).unwrap();
        fs::write(site.join("manifest.json"), b"{}").unwrap();
        let pending = spool.pending("job-1").unwrap();
        assert_eq!(pending.len(), 1);
        let kept = spool
            .set_aside("job-1", &pending[0], "refused (422): too large")
            .unwrap();
        assert!(spool.pending("job-1").unwrap().is_empty());
        assert_eq!(spool.jobs().unwrap(), vec!["job-1".to_string()]);
        assert_eq!(
            fs::read_to_string(kept.join("refused.txt")).unwrap(),
            "refused (422): too large"
        );
        assert!(kept.join("manifest.json").exists());
        // A restart's clean-up leaves what was set aside alone.
        Spool::open(root.clone()).unwrap();
        spool.forget("job-1").unwrap();
        assert!(kept.join("manifest.json").exists());
        fs::remove_dir_all(&root).unwrap();
    }
}

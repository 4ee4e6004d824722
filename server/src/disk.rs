//! How much room the data directory's filesystem has left: reported by `/healthz` and
//! `/metrics`, so a disk filling up is seen (and alerted on) before uploads fail with 507.

use std::path::Path;

/// A filesystem's space, bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DiskSpace {
    /// Free to this (unprivileged) process.
    pub free_bytes: u64,
    /// The filesystem's size.
    pub size_bytes: u64,
}

/// Below this much free space `/healthz` reports the server unhealthy: a still or a commit
/// might not fit.
pub const MIN_FREE_BYTES: u64 = 256 * 1024 * 1024;

/// The space of the filesystem holding `dir`.
pub fn space(dir: &Path) -> std::io::Result<DiskSpace> {
    let stat = rustix::fs::statvfs(dir).map_err(std::io::Error::from)?;
    Ok(DiskSpace {
        free_bytes: stat.f_bavail.saturating_mul(stat.f_frsize),
        size_bytes: stat.f_blocks.saturating_mul(stat.f_frsize),
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_space_of_a_real_directory_is_within_its_size() {
        let space = super::space(&std::env::temp_dir()).unwrap_or(super::DiskSpace {
            free_bytes: 1,
            size_bytes: 0,
        });
        assert!(
            space.size_bytes > 0 && space.free_bytes <= space.size_bytes,
            "{space:?}"
        );
    }
}

//! What reviewers see, made from what the jobs domain stored: a scan's whole-slide image
//! ([`slide`]), its Rerun recordings ([`recordings`]), thumbnails ([`thumbnails`]), the scan as
//! OpenFlexure's folder ([`archive`]) and the fleet's focus quality ([`quality`]), all behind one
//! [`Review`] service and made within one budget ([`derived`]). It reads the domain and the blob
//! store through their interfaces and speaks no HTTP: [`ReviewError`] is mapped to a status once,
//! at the HTTP layer.

pub mod archive;
pub mod derived;
pub mod quality;
pub mod recordings;
pub mod slide;
pub mod thumbnails;

use std::path::PathBuf;
use std::sync::Arc;

use crate::gates::NamedGates;
use crate::jobs::{Access, BlobStore, JobError, Queue, Scope, SharedCache};
use crate::jpeg::ImageLimits;

/// Why something a reviewer asked for could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ReviewError {
    /// The jobs domain refused or failed (an unknown job is its `NotFound`).
    #[error(transparent)]
    Jobs(#[from] JobError),
    /// No room in the derived-work budget now.
    #[error(transparent)]
    Busy(#[from] derived::Busy),
    /// The job exists but what was asked of it cannot be made yet: a slide of a scan with no
    /// stored image (a conflict with its state, not a missing resource).
    #[error("{0}")]
    NotReady(String),
    /// A stored image, the disk, the shared cache or a worker failed.
    #[error("{0}")]
    Internal(String),
}

/// `e` as an internal failure, with what was being done.
pub(crate) fn internal(doing: impl std::fmt::Display, e: impl std::fmt::Display) -> ReviewError {
    ReviewError::Internal(format!("{doing}: {e}"))
}

/// The review side: everything slides, recordings, thumbnails, archives and quality figures are
/// made from, and the budget they are made within. Clones share it.
#[derive(Debug, Clone)]
pub struct Review {
    /// The jobs domain (its read side: jobs, sites, stacks).
    pub(crate) queue: Queue,
    /// Where the images are.
    pub(crate) blobs: Arc<dyn BlobStore>,
    /// Derived files every replica shares (beside images in a bucket), if any.
    pub(crate) shared: Option<Arc<dyn SharedCache>>,
    /// Derived files kept on this machine: `thumbs/`, `slides/`, `recordings/` under it.
    pub(crate) cache_dir: PathBuf,
    /// The largest image frame decoded.
    pub(crate) image_limits: ImageLimits,
    /// The budget derived work is admitted within.
    pub(crate) derived: derived::Budget,
    /// Recordings and slides being built, one build per version.
    pub(crate) builds: NamedGates,
}

impl Review {
    /// The review side over `queue` and `blobs`, caching under `cache_dir` (and in `shared`).
    pub fn new(
        queue: Queue,
        blobs: Arc<dyn BlobStore>,
        shared: Option<Arc<dyn SharedCache>>,
        cache_dir: PathBuf,
        image_limits: ImageLimits,
        derived: derived::Budget,
    ) -> Self {
        Self {
            queue,
            blobs,
            shared,
            cache_dir,
            image_limits,
            derived,
            builds: NamedGates::default(),
        }
    }

    /// The derived-work budget (for `/metrics` and the tests).
    pub fn budget(&self) -> &derived::Budget {
        &self.derived
    }

    /// A stored image's bytes.
    pub(crate) async fn read_blob(&self, sha256: &str) -> Result<Vec<u8>, ReviewError> {
        self.blobs
            .read(sha256)
            .await
            .map_err(|e| internal(format_args!("reading image {sha256}"), e))
    }

    /// A name for a temporary file nobody else will pick.
    pub(crate) fn temp_suffix() -> String {
        uuid::Uuid::new_v4().simple().to_string()
    }
}

impl Review {
    /// A scan's whole-slide image, built now unless one of the same sites is kept.
    pub async fn slide(&self, who: &Access, job_id: &str) -> Result<slide::Built, ReviewError> {
        slide::slide(self, who, job_id).await
    }

    /// A scan's slide as a tiled, pyramidal OME-TIFF file, made once.
    pub async fn slide_ome_tiff(&self, who: &Access, job_id: &str) -> Result<PathBuf, ReviewError> {
        slide::ome_tiff(self, who, job_id).await
    }

    /// The built slide's field placements, if a slide is built.
    pub async fn slide_info(
        &self,
        who: &Access,
        job_id: &str,
    ) -> Result<Option<slide::SlideInfo>, ReviewError> {
        self.queue.job(who, job_id).await?;
        Ok(slide::built_info(self, job_id))
    }

    /// The built slide as one JPEG for the review page, if a slide is built.
    pub async fn slide_preview(
        &self,
        who: &Access,
        job_id: &str,
    ) -> Result<Option<Vec<u8>>, ReviewError> {
        self.queue.job(who, job_id).await?;
        slide::preview(self, job_id).await
    }

    /// The directory of job `job_id`'s newest built slide, if any.
    pub async fn slide_dir(
        &self,
        who: &Access,
        job_id: &str,
    ) -> Result<Option<PathBuf>, ReviewError> {
        self.queue.job(who, job_id).await?;
        Ok(slide::built_dir(self, job_id))
    }

    /// A scan's Rerun recording, open: made now unless one of the same sites is cached.
    pub async fn scan_recording(
        &self,
        who: &Access,
        job_id: &str,
    ) -> Result<recordings::Recording, ReviewError> {
        recordings::scan(self, who, job_id).await
    }

    /// The focus-quality recording of the fleet within `scope`, made now, open.
    pub async fn fleet_recording(
        &self,
        scope: Scope,
    ) -> Result<recordings::Recording, ReviewError> {
        recordings::fleet(self, scope).await
    }

    /// Focus quality per microscope over the last few hundred scans within `scope`.
    pub async fn quality(
        &self,
        scope: Scope,
    ) -> Result<std::collections::BTreeMap<String, Vec<quality::JobQuality>>, ReviewError> {
        Ok(quality::quality(self, scope).await?)
    }

    /// One microscope's focus quality over its last scans, oldest first.
    pub async fn microscope_quality(
        &self,
        scope: Scope,
        name: &str,
    ) -> Result<Vec<quality::JobQuality>, ReviewError> {
        Ok(quality::microscope_quality(self, scope, name).await?)
    }

    /// A scan as the folder OpenFlexure writes, zipped while it streams: its name and its bytes.
    pub async fn archive(
        &self,
        who: &Access,
        job_id: &str,
    ) -> Result<
        (
            String,
            impl futures_util::Stream<Item = std::io::Result<bytes::Bytes>> + Send + use<>,
        ),
        ReviewError,
    > {
        let job = self.queue.job(who, job_id).await?;
        let sites = self.queue.site_records(who, job_id, None).await?;
        let name = format!("{}.zip", archive::folder_name(&job.id));
        Ok((name, archive::stream(self.blobs.clone(), job, sites)))
    }
}

//! The focus science of bloodscan, pure and synchronous: slices in, numbers out.
//!
//! - [`GreyImage`]: grey pixels from RGB8 (mean of channels, as OpenFlexure), 8-bit grey or JPEG
//!   bytes, with optional k×k binning.
//! - [`Metric`]: sharpness metrics selectable by a stable kebab-case name.
//! - [`FocusCurve`]: a metric against z; its [`Peak`], the smart stack's tall-narrow-peak
//!   [`PeakVerdict`], and Sun et al.'s [`SunCriteria`].
//! - [`curve_lag`]: the z offset between two curves of one sample (backlash).
//! - [`ChebyshevFit`]: least-squares Chebyshev series with turning points and gradients.
//! - [`DecodedStill`], [`stain_image`]: the stain alone (colourless phase contrast cancelled),
//!   for the stain-aware stack judgement.
//! - [`readout_line`]: the Pi camera's capture failure (a dark line with specks), from the image.
//!
//! ```
//! use bloodscan_focus::{ChebyshevFit, FocusCurve, GreyImage, Metric, PeakCriteria, PeakVerdict};
//!
//! // A tiny checkerboard scores higher than its blurred (flat) version.
//! let sharp = GreyImage::new(4, 4, (0..16).map(|i| ((i + i / 4) % 2 * 255) as f32).collect())?;
//! let flat = GreyImage::new(4, 4, vec![127.5; 16])?;
//! let m: Metric = "laplacian".parse()?;
//! assert!(m.score(&sharp)? > m.score(&flat)?);
//!
//! // A peaked curve gets a clear verdict, and an order-4 fit finds its maximum.
//! let z: Vec<f64> = (0..41).map(|i| i as f64 - 20.0).collect();
//! let v: Vec<f64> = z.iter().map(|z| 10.0 + 5.0 * (-(z - 1.5f64).powi(2) / 18.0).exp()).collect();
//! let curve = FocusCurve::from_xy(&z, &v)?;
//! assert_eq!(curve.analyse(&PeakCriteria::default())?.verdict, PeakVerdict::Clear);
//! let fit = ChebyshevFit::fit(&z[15..26], &v[15..26], 4)?;
//! assert!((fit.maximum().z_um - 1.5).abs() < 0.1);
//! # Ok::<(), bloodscan_focus::FocusError>(())
//! ```

pub mod artefact;
pub mod chebyshev;
pub mod curve;
pub mod drift;
pub mod error;
pub mod image;
pub mod lag;
pub mod metric;
pub mod stain;

pub use artefact::{ReadoutLine, readout_line};
pub use chebyshev::{ChebyshevFit, FitMaximum, TurningKind, TurningPoint};
pub use curve::{
    CurveAnalysis, CurvePoint, FocusCurve, MIN_CURVE_SAMPLES, Misshapen, Peak, PeakCriteria,
    PeakVerdict, Side, SunCriteria,
};
pub use drift::{DriftSample, FocalDrift, MIN_DRIFT_SAMPLES};
pub use error::{FocusError, Result};
pub use image::GreyImage;
pub use lag::{Lag, LagMethod, LagSearch, curve_lag};
pub use metric::Metric;
pub use stain::{DecodedStill, stain_image, stain_sharpness};

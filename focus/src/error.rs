//! The one error type of the focus crate.

use thiserror::Error;

/// Everything that can go wrong in focus computations; each variant names the bad input.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum FocusError {
    /// An image with zero width or height.
    #[error("image is empty ({width}x{height})")]
    EmptyImage {
        /// Width in pixels.
        width: usize,
        /// Height in pixels.
        height: usize,
    },
    /// A pixel buffer whose length does not match width × height × channels.
    #[error(
        "pixel buffer holds {actual} values, expected {expected} for {width}x{height}x{channels}"
    )]
    BufferLength {
        /// Width in pixels.
        width: usize,
        /// Height in pixels.
        height: usize,
        /// Channels per pixel.
        channels: usize,
        /// Expected buffer length.
        expected: usize,
        /// Actual buffer length.
        actual: usize,
    },
    /// A pixel value that is NaN or infinite.
    #[error("pixel {index} is not finite")]
    NonFinitePixel {
        /// Index of the first bad pixel.
        index: usize,
    },
    /// An image too small for the chosen metric or operation.
    #[error("{what} needs at least {min_width}x{min_height} pixels, the image is {width}x{height}")]
    ImageTooSmall {
        /// The metric or operation.
        what: &'static str,
        /// Minimum width.
        min_width: usize,
        /// Minimum height.
        min_height: usize,
        /// Actual width.
        width: usize,
        /// Actual height.
        height: usize,
    },
    /// A binning factor of zero.
    #[error("binning factor must be at least 1, got {0}")]
    BadBinning(usize),
    /// JPEG bytes that could not be decoded.
    #[error("cannot decode JPEG: {0}")]
    JpegDecode(String),
    /// A metric that needs the encoded frame (jpeg-size) was asked to score decoded pixels.
    #[error("metric `jpeg-size` needs the encoded frame, not decoded pixels")]
    NeedsEncodedFrame,
    /// An unknown metric name.
    #[error("unknown metric `{name}` (known: {known})")]
    UnknownMetric {
        /// The name given.
        name: String,
        /// The known names, comma-separated.
        known: String,
    },
    /// A curve or fit sample whose z or value is NaN or infinite.
    #[error("sample {index} is not finite (z_um={z_um}, value={value})")]
    NonFiniteSample {
        /// Index of the sample.
        index: usize,
        /// Its z.
        z_um: f64,
        /// Its value.
        value: f64,
    },
    /// Too few samples for the requested analysis.
    #[error("{what} needs at least {needed} samples, got {got}")]
    TooFewSamples {
        /// The analysis.
        what: &'static str,
        /// Minimum count.
        needed: usize,
        /// Actual count.
        got: usize,
    },
    /// All samples share one z (or the range is otherwise unusable).
    #[error("degenerate z range: all samples lie within {span_um} µm")]
    DegenerateRange {
        /// The z span found.
        span_um: f64,
    },
    /// Two inputs whose lengths must match and do not.
    #[error("length mismatch: {left} z values but {right} values")]
    LengthMismatch {
        /// First length.
        left: usize,
        /// Second length.
        right: usize,
    },
    /// A parameter outside its valid range.
    #[error("invalid parameter {name}: {reason}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// Why it is invalid.
        reason: String,
    },
    /// The least-squares system is rank-deficient (too few distinct z for the order).
    #[error("fit is ill-conditioned: {0}")]
    IllConditioned(String),
    /// Two curves do not overlap enough in z to be compared.
    #[error("curves overlap over {overlap_um} µm, need at least {needed_um} µm")]
    InsufficientOverlap {
        /// Overlap found.
        overlap_um: f64,
        /// Overlap needed.
        needed_um: f64,
    },
}

/// Result alias for the focus crate.
pub type Result<T, E = FocusError> = std::result::Result<T, E>;

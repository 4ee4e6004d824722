//! The simulator's scenario: every parameter, with documented defaults (the built-in blood
//! scenario at 100×). A TOML file may set any subset; unknown keys are errors.

use std::path::{Path, PathBuf};

use bloodscan_microscope::device::{
    OIL_100X_FOV_WIDTH_UM, OPENFLEXURE_XY_STEP_UM, OPENFLEXURE_XY_TRAVEL_STEPS,
    OPENFLEXURE_Z_TRAVEL_STEPS, fov_um,
};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Why a scenario could not be loaded.
#[derive(Debug, Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("cannot read scenario {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Not valid TOML, an unknown key, or a wrong type (the message names the key).
    #[error("scenario {origin}: {message}")]
    Parse {
        /// The file, or "built-in".
        origin: String,
        /// The parser's message, one line.
        message: String,
    },
    /// A value outside its physical range.
    #[error("scenario key `{key}`: {reason}")]
    Invalid {
        /// Dotted key.
        key: &'static str,
        /// What is wrong.
        reason: String,
    },
}

/// What is on the slide.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SampleKind {
    /// A thin Giemsa-stained blood smear.
    Blood,
    /// Sparse beads on a clear slide (JPEG size inverts).
    Beads,
    /// A single straight absorbing edge (a USAF bar).
    Edge,
    /// Nothing: a clean slide.
    Empty,
}

/// The slide.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SampleConfig {
    /// What is on it.
    pub kind: SampleKind,
    /// Red cells per mm² (≈ 250 per 100× field at the default).
    pub rbc_per_mm2: f64,
    /// Red-cell diameter mean and spread, µm.
    pub rbc_diameter_um: f64,
    /// Spread of the red-cell diameter, µm.
    pub rbc_diameter_sd_um: f64,
    /// Fraction of red cells carrying a ring-form parasite.
    pub parasitemia: f64,
    /// White cells per mm².
    pub wbc_per_mm2: f64,
    /// Platelets per mm².
    pub platelets_per_mm2: f64,
    /// Beads per mm² (for `beads`).
    pub beads_per_mm2: f64,
    /// Bead diameter, µm.
    pub bead_diameter_um: f64,
    /// Peak stain absorbance of a red cell (natural log units, green channel).
    pub rbc_absorbance: f64,
    /// Strength of the red cells' weak-phase defocus term (0 = pure absorbers, right for a
    /// stained smear; even 0.005 skews the JPEG peak by µm, as for unstained cells).
    pub phase_strength: f64,
}

impl Default for SampleConfig {
    fn default() -> Self {
        Self {
            kind: SampleKind::Blood,
            rbc_per_mm2: 17_000.0,
            rbc_diameter_um: 7.5,
            rbc_diameter_sd_um: 0.5,
            parasitemia: 0.02,
            wbc_per_mm2: 40.0,
            platelets_per_mm2: 900.0,
            beads_per_mm2: 300.0,
            bead_diameter_um: 3.0,
            rbc_absorbance: 0.45,
            phase_strength: 0.0,
        }
    }
}

/// The objective and illumination.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OpticsConfig {
    /// Magnification (100 or 40 in the built-in presets).
    pub magnification: f64,
    /// Numerical aperture.
    pub na: f64,
    /// Refractive index of the immersion medium (1.515 oil, 1.0 air).
    pub immersion_index: f64,
    /// Field of view width at the sample for the full sensor, µm (height follows 4:3).
    pub fov_width_um: f64,
    /// Effective illumination NA: the defocus blur of absorbing features grows as NA_ill·|Δz|
    /// (0.05 gives the paper's ~25 µm JPEG-size FWHM at 100×).
    pub illumination_na: f64,
    /// Fraction of the contrast imaged at the objective's full NA (blurs fast with defocus).
    pub fine_fraction: f64,
    /// Wavelength, µm.
    pub wavelength_um: f64,
}

impl OpticsConfig {
    /// The 100×/1.25 oil objective of the paper's blood scans.
    pub fn oil_100x() -> Self {
        Self {
            magnification: 100.0,
            na: 1.25,
            immersion_index: 1.515,
            fov_width_um: OIL_100X_FOV_WIDTH_UM,
            illumination_na: 0.05,
            fine_fraction: 0.2,
            wavelength_um: 0.55,
        }
    }

    /// A 40×/0.65 dry objective.
    pub fn dry_40x() -> Self {
        Self {
            magnification: 40.0,
            na: 0.65,
            immersion_index: 1.0,
            fov_width_um: 320.0,
            illumination_na: 0.05,
            fine_fraction: 0.2,
            wavelength_um: 0.55,
        }
    }

    /// Field of view at the sample (width, height), µm: the Pi camera's sensor is 4:3.
    pub fn fov_um(&self) -> (f64, f64) {
        fov_um(self.fov_width_um)
    }

    /// Lateral resolution 0.61 λ / NA, µm.
    pub fn resolution_um(&self) -> f64 {
        0.61 * self.wavelength_um / self.na
    }

    /// Depth of field λn/NA² + n·e/(M·NA) with the Pi camera's 1.12 µm pixel, µm.
    pub fn depth_of_field_um(&self) -> f64 {
        let n = self.immersion_index;
        self.wavelength_um * n / (self.na * self.na) + n * 1.12 / (self.magnification * self.na)
    }

    /// In-focus blur σ (diffraction), µm: the Gaussian equivalent of the Airy core.
    pub fn sigma0_um(&self) -> f64 {
        0.21 * self.wavelength_um / self.na
    }

    /// Geometric blur σ per µm of defocus at the objective's full NA.
    pub fn sigma_per_um_full_na(&self) -> f64 {
        let half_angle = (self.na / self.immersion_index).clamp(0.0, 0.999).asin();
        // A uniform disc of radius r has σ = r/2; r = |Δz|·tan(θ).
        0.5 * half_angle.tan()
    }
}

impl Default for OpticsConfig {
    fn default() -> Self {
        Self::oil_100x()
    }
}

/// The motorised stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StageConfig {
    /// z movement per half-step, µm.
    pub z_step_um: f64,
    /// Microscope-to-microscope spread of the z step, µm.
    pub z_step_sd_um: f64,
    /// x/y movement per half-step, µm.
    pub xy_step_um: f64,
    /// Spread of the x/y step, µm.
    pub xy_step_sd_um: f64,
    /// Mean backlash on a reversal, steps (drawn per axis).
    pub backlash_mean_steps: f64,
    /// Spread of the backlash, steps.
    pub backlash_sd_steps: f64,
    /// Fixed backlash per axis [x, y, z], steps, instead of drawing it.
    pub backlash_steps: Option<[f64; 3]>,
    /// Random positional error added at the end of each move, µm (σ).
    pub position_noise_um: f64,
    /// Probability that a move loses steps.
    pub missed_step_probability: f64,
    /// Steps lost when it does.
    pub missed_steps: i64,
    /// x/y travel either side of zero, steps (12 mm in all).
    pub xy_travel_steps: i64,
    /// z travel either side of zero, steps (4 mm in all).
    pub z_travel_steps: i64,
    /// How far above the focal plane the objective meets the slide, µm.
    pub strike_above_focus_um: f64,
}

impl Default for StageConfig {
    fn default() -> Self {
        Self {
            z_step_um: 0.05,
            z_step_sd_um: 0.002,
            xy_step_um: OPENFLEXURE_XY_STEP_UM,
            xy_step_sd_um: 0.006,
            backlash_mean_steps: 137.0,
            backlash_sd_steps: 19.0,
            backlash_steps: None,
            position_noise_um: 0.01,
            missed_step_probability: 0.0,
            missed_steps: 0,
            xy_travel_steps: OPENFLEXURE_XY_TRAVEL_STEPS,
            z_travel_steps: OPENFLEXURE_Z_TRAVEL_STEPS,
            strike_above_focus_um: 150.0,
        }
    }
}

/// The camera's sensor and encoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    /// Full well of one sensor pixel, e⁻.
    pub full_well_e: f64,
    /// Read noise, e⁻ (σ).
    pub read_noise_e: f64,
    /// Clear-slide exposure as a fraction of the full well.
    pub exposure_fraction: f64,
    /// JPEG quality of the MJPEG preview stream (4:2:0).
    pub stream_quality: u8,
    /// JPEG quality of stills (4:4:4).
    pub still_quality: u8,
    /// Preview stream width.
    pub preview_width: u32,
    /// Preview stream height.
    pub preview_height: u32,
    /// Probability that a still has a capture failure (a dark line with white specks).
    pub capture_failure_rate: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            full_well_e: 4300.0,
            read_noise_e: 2.8,
            exposure_fraction: 0.7,
            stream_quality: 75,
            still_quality: 95,
            preview_width: 320,
            preview_height: 240,
            capture_failure_rate: 0.0,
        }
    }
}

/// Modelled durations: what virtual time advances by.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TimingConfig {
    /// Top z speed, steps/s.
    pub z_speed_steps_per_s: f64,
    /// Top x/y speed, steps/s.
    pub xy_speed_steps_per_s: f64,
    /// Acceleration, steps/s².
    pub accel_steps_per_s2: f64,
    /// Fixed cost of each move command (serial round trip, planning), s.
    pub move_overhead_s: f64,
    /// Preview frames per second.
    pub preview_fps: f64,
    /// Delay from exposure to a frame's arrival, s.
    pub preview_latency_s: f64,
    /// Capture time of an 832×624 (or smaller) still, s.
    pub still_small_s: f64,
    /// Capture time of a full-resolution still, s.
    pub still_full_s: f64,
}

impl Default for TimingConfig {
    fn default() -> Self {
        Self {
            z_speed_steps_per_s: 2000.0,
            xy_speed_steps_per_s: 2000.0,
            accel_steps_per_s2: 8000.0,
            move_overhead_s: 0.03,
            preview_fps: 25.0,
            preview_latency_s: 0.06,
            still_small_s: 0.45,
            still_full_s: 1.9,
        }
    }
}

/// Where the sample is in focus: a tilted, curved surface that drifts with time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FocalSurfaceConfig {
    /// Focal height at the stage origin, µm of physical z.
    pub z0_um: f64,
    /// Tilt along x, µm per mm.
    pub tilt_x_um_per_mm: f64,
    /// Tilt along y, µm per mm.
    pub tilt_y_um_per_mm: f64,
    /// Bowl curvature, µm per mm².
    pub curvature_um_per_mm2: f64,
    /// Smooth random unevenness of the slide, µm (σ).
    pub roughness_um: f64,
    /// Length scale of that unevenness, µm.
    pub roughness_scale_um: f64,
    /// Thermal drift of focus, µm per minute.
    pub drift_um_per_min: f64,
}

impl Default for FocalSurfaceConfig {
    fn default() -> Self {
        Self {
            z0_um: 12.0,
            tilt_x_um_per_mm: 2.5,
            tilt_y_um_per_mm: -1.5,
            curvature_um_per_mm2: 0.3,
            roughness_um: 0.4,
            roughness_scale_um: 400.0,
            drift_um_per_min: 0.05,
        }
    }
}

/// A whole simulated microscope and slide.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Scenario {
    /// Seed of everything random: the slide, the microscope's quirks, the noise.
    pub seed: u64,
    /// The slide.
    pub sample: SampleConfig,
    /// Objective and illumination.
    pub optics: OpticsConfig,
    /// Stage mechanics.
    pub stage: StageConfig,
    /// Sensor and encoder.
    pub camera: CameraConfig,
    /// Modelled durations.
    pub timing: TimingConfig,
    /// The focal surface.
    pub focal_surface: FocalSurfaceConfig,
}

impl Scenario {
    /// The built-in scenario: a thin blood smear at 100× with the paper's backlash.
    pub fn default_blood() -> Self {
        Self::default()
    }

    /// Parses TOML and validates every value.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ScenarioError> {
        let s: Scenario = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            origin: origin.to_string(),
            message: e.message().split_whitespace().collect::<Vec<_>>().join(" "),
        })?;
        s.validate()?;
        Ok(s)
    }

    /// Reads a TOML scenario file.
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Checks every value against its physical range.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        let o = &self.optics;
        let (st, c, t, s) = (&self.stage, &self.camera, &self.timing, &self.sample);
        let positive: [(&'static str, f64); 17] = [
            ("optics.na", o.na),
            ("optics.magnification", o.magnification),
            ("optics.immersion_index", o.immersion_index),
            ("optics.fov_width_um", o.fov_width_um),
            ("optics.illumination_na", o.illumination_na),
            ("optics.wavelength_um", o.wavelength_um),
            ("stage.z_step_um", st.z_step_um),
            ("stage.xy_step_um", st.xy_step_um),
            ("camera.full_well_e", c.full_well_e),
            ("camera.exposure_fraction", c.exposure_fraction),
            ("timing.z_speed_steps_per_s", t.z_speed_steps_per_s),
            ("timing.xy_speed_steps_per_s", t.xy_speed_steps_per_s),
            ("timing.accel_steps_per_s2", t.accel_steps_per_s2),
            ("timing.preview_fps", t.preview_fps),
            ("sample.rbc_diameter_um", s.rbc_diameter_um),
            ("sample.bead_diameter_um", s.bead_diameter_um),
            ("stage.strike_above_focus_um", st.strike_above_focus_um),
        ];
        for (key, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(key, format!("must be a positive number, got {v}")));
            }
        }
        let non_negative: [(&'static str, f64); 20] = [
            ("stage.z_step_sd_um", st.z_step_sd_um),
            ("stage.xy_step_sd_um", st.xy_step_sd_um),
            ("stage.backlash_mean_steps", st.backlash_mean_steps),
            ("stage.backlash_sd_steps", st.backlash_sd_steps),
            ("stage.position_noise_um", st.position_noise_um),
            ("camera.read_noise_e", c.read_noise_e),
            ("timing.move_overhead_s", t.move_overhead_s),
            ("timing.preview_latency_s", t.preview_latency_s),
            ("timing.still_small_s", t.still_small_s),
            ("timing.still_full_s", t.still_full_s),
            ("sample.rbc_per_mm2", s.rbc_per_mm2),
            ("sample.rbc_diameter_sd_um", s.rbc_diameter_sd_um),
            ("sample.wbc_per_mm2", s.wbc_per_mm2),
            ("sample.platelets_per_mm2", s.platelets_per_mm2),
            ("sample.beads_per_mm2", s.beads_per_mm2),
            ("sample.rbc_absorbance", s.rbc_absorbance),
            ("sample.phase_strength", s.phase_strength),
            (
                "focal_surface.roughness_um",
                self.focal_surface.roughness_um,
            ),
            (
                "focal_surface.roughness_scale_um",
                self.focal_surface.roughness_scale_um,
            ),
            ("optics.fine_fraction", o.fine_fraction),
        ];
        for (key, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(key, format!("must be zero or positive, got {v}")));
            }
        }
        let fractions: [(&'static str, f64); 5] = [
            ("optics.fine_fraction", o.fine_fraction),
            ("sample.parasitemia", s.parasitemia),
            ("stage.missed_step_probability", st.missed_step_probability),
            ("camera.capture_failure_rate", c.capture_failure_rate),
            ("camera.exposure_fraction", c.exposure_fraction),
        ];
        for (key, v) in fractions {
            if !(0.0..=1.0).contains(&v) {
                return Err(invalid(key, format!("must lie in [0, 1], got {v}")));
            }
        }
        if o.na >= o.immersion_index {
            return Err(invalid(
                "optics.na",
                format!(
                    "NA {} must be below the immersion index {}",
                    o.na, o.immersion_index
                ),
            ));
        }
        if let Some(b) = st.backlash_steps
            && let Some(v) = b.iter().find(|v| !(v.is_finite() && **v >= 0.0))
        {
            return Err(invalid(
                "stage.backlash_steps",
                format!("must be ≥ 0, got {v}"),
            ));
        }
        if st.missed_steps < 0 {
            return Err(invalid("stage.missed_steps", "must be ≥ 0".into()));
        }
        if st.xy_travel_steps <= 0 || st.z_travel_steps <= 0 {
            return Err(invalid(
                "stage.xy_travel_steps",
                "travel must be positive".into(),
            ));
        }
        for (key, q) in [
            ("camera.stream_quality", c.stream_quality),
            ("camera.still_quality", c.still_quality),
        ] {
            if !(1..=100).contains(&q) {
                return Err(invalid(key, format!("JPEG quality must be 1–100, got {q}")));
            }
        }
        if !(16..=4096).contains(&c.preview_width) || !(16..=4096).contains(&c.preview_height) {
            return Err(invalid(
                "camera.preview_width",
                "preview size must be 16–4096 pixels".into(),
            ));
        }
        let fs = &self.focal_surface;
        for (key, v) in [
            ("focal_surface.z0_um", fs.z0_um),
            ("focal_surface.tilt_x_um_per_mm", fs.tilt_x_um_per_mm),
            ("focal_surface.tilt_y_um_per_mm", fs.tilt_y_um_per_mm),
            (
                "focal_surface.curvature_um_per_mm2",
                fs.curvature_um_per_mm2,
            ),
            ("focal_surface.drift_um_per_min", fs.drift_um_per_min),
        ] {
            if !v.is_finite() {
                return Err(invalid(key, "must be finite".into()));
            }
        }
        Ok(())
    }
}

fn invalid(key: &'static str, reason: String) -> ScenarioError {
    ScenarioError::Invalid { key, reason }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_file_is_the_default_blood_scenario() {
        assert_eq!(
            Scenario::from_toml("", "t").unwrap(),
            Scenario::default_blood()
        );
    }

    #[test]
    fn partial_files_override_only_what_they_say() {
        let s =
            Scenario::from_toml("seed = 7\n[stage]\nbacklash_steps = [0, 0, 200]\n", "t").unwrap();
        assert_eq!(s.seed, 7);
        assert_eq!(s.stage.backlash_steps, Some([0.0, 0.0, 200.0]));
        assert_eq!(s.stage.z_step_um, 0.05);
    }

    #[test]
    fn unknown_keys_and_impossible_values_are_named() {
        let e = Scenario::from_toml("[optics]\nnumerical_aperture = 1.2\n", "s.toml").unwrap_err();
        assert!(e.to_string().contains("numerical_aperture"), "{e}");
        let e = Scenario::from_toml("[optics]\nna = 0\n", "s.toml").unwrap_err();
        assert!(e.to_string().contains("optics.na"), "{e}");
        let e = Scenario::from_toml("[stage]\nbacklash_mean_steps = -3\n", "s.toml").unwrap_err();
        assert!(e.to_string().contains("stage.backlash_mean_steps"), "{e}");
        let e = Scenario::from_toml("[optics]\nna = 1.6\n", "s.toml").unwrap_err();
        assert!(e.to_string().contains("immersion index"), "{e}");
        let e = Scenario::load(Path::new("/nonexistent/scenario.toml")).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/scenario.toml"), "{e}");
    }

    #[test]
    fn optics_figures_match_the_reference_table() {
        let o = OpticsConfig::oil_100x();
        assert!((o.resolution_um() - 0.27).abs() < 0.005);
        assert!(
            (o.depth_of_field_um() - 0.55).abs() < 0.1,
            "{}",
            o.depth_of_field_um()
        );
        assert!((OpticsConfig::dry_40x().depth_of_field_um() - 1.35).abs() < 0.2);
    }
}

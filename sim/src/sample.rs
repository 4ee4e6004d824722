//! The slide: features generated lazily per tile from the seed, so any field of the 12 × 12 mm
//! travel renders the same every time, and only the tiles a field touches are ever generated.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Poisson};

use crate::scenario::{SampleConfig, SampleKind};

/// Side of a generation tile, µm.
const TILE_UM: f64 = 50.0;

/// One absorbing (and, for red cells, phase-shifting) object on the slide, in µm.
#[derive(Debug, Clone, PartialEq)]
pub enum Feature {
    /// A red cell: a disc with a pale centre, maybe carrying a ring-form parasite.
    RedCell {
        /// Centre x, µm.
        x_um: f64,
        /// Centre y, µm.
        y_um: f64,
        /// Radius, µm.
        r_um: f64,
        /// A ring parasite: (dx, dy) of the ring centre from the cell centre, ring radius.
        ring: Option<(f64, f64, f64)>,
    },
    /// A white cell: pale cytoplasm around a dark, lobed nucleus.
    WhiteCell {
        /// Centre x, µm.
        x_um: f64,
        /// Centre y, µm.
        y_um: f64,
        /// Radius, µm.
        r_um: f64,
        /// Nucleus lobes: offsets from the centre and radius.
        lobes: Vec<(f64, f64, f64)>,
    },
    /// A platelet.
    Platelet {
        /// Centre x, µm.
        x_um: f64,
        /// Centre y, µm.
        y_um: f64,
        /// Radius, µm.
        r_um: f64,
    },
    /// A bead: a dark rim around a nearly clear centre.
    Bead {
        /// Centre x, µm.
        x_um: f64,
        /// Centre y, µm.
        y_um: f64,
        /// Radius, µm.
        r_um: f64,
    },
    /// An opaque half-plane x > `x_um` (a USAF bar's edge), tilted slightly.
    Edge {
        /// Where it crosses y = 0, µm.
        x_um: f64,
        /// Its tilt, radians.
        angle_rad: f64,
    },
}

impl Feature {
    /// Centre and outer radius, for culling (edges are everywhere).
    pub fn bounds(&self) -> Option<(f64, f64, f64)> {
        match *self {
            Feature::RedCell {
                x_um, y_um, r_um, ..
            }
            | Feature::WhiteCell {
                x_um, y_um, r_um, ..
            }
            | Feature::Platelet { x_um, y_um, r_um }
            | Feature::Bead { x_um, y_um, r_um } => Some((x_um, y_um, r_um)),
            Feature::Edge { .. } => None,
        }
    }
}

/// A slide generated from a seed.
#[derive(Debug, Clone)]
pub struct Sample {
    config: SampleConfig,
    seed: u64,
}

/// SplitMix64 finaliser: decorrelates nearby tile coordinates into independent seeds.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Sample {
    /// The slide described by `config`, laid out by `seed`.
    pub fn new(config: SampleConfig, seed: u64) -> Self {
        Self { config, seed }
    }

    /// What kind of slide it is.
    pub fn kind(&self) -> SampleKind {
        self.config.kind
    }

    /// Every feature that may overlap the rectangle `[x0, x1] × [y0, y1]` (µm).
    pub fn features_in(&self, x0: f64, y0: f64, x1: f64, y1: f64) -> Vec<Feature> {
        if self.config.kind == SampleKind::Edge {
            return vec![Feature::Edge {
                x_um: 5.0,
                angle_rad: 0.03,
            }];
        }
        // Features reach at most ~8 µm beyond their tile.
        let margin = 8.0;
        let (tx0, tx1) = (
            ((x0 - margin) / TILE_UM).floor() as i64,
            ((x1 + margin) / TILE_UM).floor() as i64,
        );
        let (ty0, ty1) = (
            ((y0 - margin) / TILE_UM).floor() as i64,
            ((y1 + margin) / TILE_UM).floor() as i64,
        );
        let mut out = Vec::new();
        for ty in ty0..=ty1 {
            for tx in tx0..=tx1 {
                out.extend(self.tile(tx, ty).into_iter().filter(|f| {
                    f.bounds().is_none_or(|(x, y, r)| {
                        x + r >= x0 && x - r <= x1 && y + r >= y0 && y - r <= y1
                    })
                }));
            }
        }
        out
    }

    fn tile(&self, tx: i64, ty: i64) -> Vec<Feature> {
        let key = mix(self.seed ^ mix((tx as u64).wrapping_mul(0x9E37_79B9) ^ mix(ty as u64)));
        let mut rng = ChaCha8Rng::seed_from_u64(key);
        let area_mm2 = (TILE_UM / 1000.0).powi(2);
        let (ox, oy) = (tx as f64 * TILE_UM, ty as f64 * TILE_UM);
        let c = &self.config;
        let count = |per_mm2: f64, rng: &mut ChaCha8Rng| -> u64 {
            let mean = per_mm2 * area_mm2;
            if mean <= 0.0 {
                return 0;
            }
            Poisson::new(mean).map_or(0, |p| p.sample(rng) as u64)
        };
        let mut out = Vec::new();
        let place = |rng: &mut ChaCha8Rng| {
            (
                ox + rng.random::<f64>() * TILE_UM,
                oy + rng.random::<f64>() * TILE_UM,
            )
        };
        match c.kind {
            SampleKind::Blood => {
                let diameter = Normal::new(c.rbc_diameter_um, c.rbc_diameter_sd_um.max(1e-9)).ok();
                for _ in 0..count(c.rbc_per_mm2, &mut rng) {
                    let (x_um, y_um) = place(&mut rng);
                    let d = diameter
                        .map_or(c.rbc_diameter_um, |n| n.sample(&mut rng))
                        .max(3.0);
                    let r_um = d / 2.0;
                    let ring = (rng.random::<f64>() < c.parasitemia).then(|| {
                        let (a, off) = (
                            rng.random::<f64>() * std::f64::consts::TAU,
                            rng.random::<f64>() * 0.4 * r_um,
                        );
                        (
                            off * a.cos(),
                            off * a.sin(),
                            0.6 + rng.random::<f64>() * 0.4,
                        )
                    });
                    out.push(Feature::RedCell {
                        x_um,
                        y_um,
                        r_um,
                        ring,
                    });
                }
                for _ in 0..count(c.wbc_per_mm2, &mut rng) {
                    let (x_um, y_um) = place(&mut rng);
                    let r_um = 6.0 + rng.random::<f64>() * 1.5;
                    let lobes = (0..3 + (rng.random::<f64>() * 2.0) as usize)
                        .map(|_| {
                            let a = rng.random::<f64>() * std::f64::consts::TAU;
                            let off = rng.random::<f64>() * 0.45 * r_um;
                            (
                                off * a.cos(),
                                off * a.sin(),
                                1.6 + rng.random::<f64>() * 0.8,
                            )
                        })
                        .collect();
                    out.push(Feature::WhiteCell {
                        x_um,
                        y_um,
                        r_um,
                        lobes,
                    });
                }
                for _ in 0..count(c.platelets_per_mm2, &mut rng) {
                    let (x_um, y_um) = place(&mut rng);
                    out.push(Feature::Platelet {
                        x_um,
                        y_um,
                        r_um: 1.0 + rng.random::<f64>() * 0.5,
                    });
                }
            }
            SampleKind::Beads => {
                for _ in 0..count(c.beads_per_mm2, &mut rng) {
                    let (x_um, y_um) = place(&mut rng);
                    out.push(Feature::Bead {
                        x_um,
                        y_um,
                        r_um: c.bead_diameter_um / 2.0,
                    });
                }
            }
            SampleKind::Edge | SampleKind::Empty => {}
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_are_deterministic_and_dense_as_configured() {
        let s = Sample::new(SampleConfig::default(), 42);
        let a = s.features_in(-70.0, -52.5, 70.0, 52.5);
        assert_eq!(a, s.features_in(-70.0, -52.5, 70.0, 52.5));
        let red = a.iter().filter(|f| matches!(f, Feature::RedCell { x_um, y_um, .. } if x_um.abs() < 70.0 && y_um.abs() < 52.5)).count();
        // 17 000 per mm² over a 140 × 105 µm field: 250 ± Poisson noise.
        assert!((180..330).contains(&red), "{red} red cells in a 100x field");
        let other = Sample::new(SampleConfig::default(), 43).features_in(-70.0, -52.5, 70.0, 52.5);
        assert_ne!(a, other);
    }

    #[test]
    fn far_corners_of_the_travel_have_cells_too() {
        let s = Sample::new(SampleConfig::default(), 1);
        assert!(s.features_in(5900.0, -5990.0, 5990.0, -5900.0).len() > 50);
    }
}

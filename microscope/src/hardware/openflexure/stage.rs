//! The stage through an OpenFlexure server: absolute moves run as actions, one at a time,
//! timed by the server's own timestamps where it gives them.

// The connection's imports and helpers, shared by its parts.
#[allow(clippy::wildcard_imports)]
use super::*;

/// A position as both APIs write it.
#[derive(Debug, Deserialize)]
struct Position {
    x: i64,
    y: i64,
    z: i64,
}

impl OpenFlexure {
    /// The stage position the server reports.
    pub(super) fn position(&self) -> Result<Steps3, HardwareError> {
        let url = self.path("/instrument/state/stage/position", "/stage/position");
        let p: Position = self.get_json(&url)?;
        Ok(Steps3::new(p.x, p.y, p.z))
    }

    /// The stage, with `travel` enforced here (the server enforces none); move spans are read on
    /// `clock`.
    pub fn stage(&self, travel: Travel, clock: RealClock) -> OpenFlexureStage {
        OpenFlexureStage {
            of: self.clone(),
            travel,
            clock,
            moving: None,
            last_span_s: None,
        }
    }
}

/// The stage of an OpenFlexure server.
#[derive(Debug)]
pub struct OpenFlexureStage {
    of: OpenFlexure,
    travel: Travel,
    clock: RealClock,
    /// The move in flight and its target.
    moving: Option<(Invocation, Steps3)>,
    /// The last finished move's span by the server's timestamps, on `clock`.
    last_span_s: Option<(f64, f64)>,
}

impl OpenFlexureStage {
    /// Checks a finished move's end against its target, and notes its span.
    fn check_arrival(&mut self, target: Steps3, inv: &Invocation) -> Result<Steps3, HardwareError> {
        self.last_span_s = self.of.span_s(inv, &self.clock);
        let at = self.position()?;
        if inv.status == "completed" && at != target {
            return Err(protocol(format!(
                "the move to {target} ended at {at}: position contradicts the move"
            )));
        }
        Ok(at)
    }
}

impl Stage for OpenFlexureStage {
    fn position(&mut self) -> Result<Steps3, HardwareError> {
        self.of.position()
    }

    fn start_move_to(&mut self, target: Steps3) -> Result<(), HardwareError> {
        if let Some(axis) = self.travel.violation(target) {
            return Err(HardwareError::OutOfTravel { target, axis });
        }
        if self.is_moving()? {
            return Err(HardwareError::Busy);
        }
        let (x, y, z) = (target.x_steps, target.y_steps, target.z_steps);
        self.last_span_s = None;
        let (url, body) = match self.of.api {
            ApiVersion::V2 => (
                self.of.url("/api/v2/actions/stage/move"),
                json!({"x": x, "y": y, "z": z, "absolute": true}),
            ),
            ApiVersion::V3 => (
                self.of.url("/stage/move_absolute"),
                json!({"x": x, "y": y, "z": z}),
            ),
        };
        let inv = self.of.invoke(&url, &body)?;
        self.moving = Some((inv, target));
        Ok(())
    }

    fn is_moving(&mut self) -> Result<bool, HardwareError> {
        let Some((inv, target)) = self.moving.take() else {
            return Ok(false);
        };
        let now = self.of.poll(&inv)?;
        if now.status == "error" {
            return Err(protocol(format!(
                "{}: the move to {target} failed: {}",
                self.of.invocation_url(&now),
                now.failure()
            )));
        }
        if now.finished() {
            self.check_arrival(target, &now)?;
            return Ok(false);
        }
        self.moving = Some((now, target));
        Ok(true)
    }

    fn wait_until_stopped(&mut self, timeout_s: f64) -> Result<Steps3, HardwareError> {
        if !(timeout_s.is_finite() && timeout_s >= 0.0) {
            return Err(HardwareError::Invalid(format!("timeout {timeout_s} s")));
        }
        let Some((inv, target)) = self.moving.take() else {
            return self.position();
        };
        let done = self.of.wait(inv, Duration::from_secs_f64(timeout_s))?;
        self.check_arrival(target, &done)
    }

    fn stop(&mut self) -> Result<Steps3, HardwareError> {
        if let Some((inv, _)) = self.moving.take() {
            self.of.cancel(&inv);
        }
        self.position()
    }

    fn travel(&self) -> Travel {
        self.travel
    }

    fn last_move_span_s(&self) -> Option<(f64, f64)> {
        self.last_span_s
    }
}

//! The server's clock against ours, from each request's `timeRequested`: v3 invocations are
//! timed by their own timestamps, which the server writes in naive local time.

// The connection's imports and helpers, shared by its parts.
#[allow(clippy::wildcard_imports)]
use super::*;

/// The server's clock against ours: samples of (server time − our time) at each request's
/// midpoint, from `timeRequested`; their median is the offset.
#[derive(Debug, Default)]
pub(super) struct ServerClock {
    samples: Mutex<VecDeque<f64>>,
}

/// Offset samples kept.
const CLOCK_SAMPLES: usize = 32;

impl ServerClock {
    pub(super) fn add(&self, server_s: f64, local_mid_unix_s: f64) {
        let mut s = self.samples.lock().unwrap_or_else(|p| p.into_inner());
        if s.len() >= CLOCK_SAMPLES {
            s.pop_front();
        }
        s.push_back(server_s - local_mid_unix_s);
    }

    /// Server time − Unix time, s, once measured.
    pub(super) fn offset_s(&self) -> Option<f64> {
        let s = self.samples.lock().unwrap_or_else(|p| p.into_inner());
        let mut v: Vec<f64> = s.iter().copied().collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        Some(v[v.len() / 2])
    }

    /// Our Unix time of the server's timestamp `iso`.
    pub(super) fn to_unix_s(&self, iso: &str) -> Option<f64> {
        Some(parse_iso_s(iso)? - self.offset_s()?)
    }
}

/// Seconds since 1970 of an ISO 8601 date-time (`YYYY-MM-DDTHH:MM:SS[.frac][Z|±HH:MM]`); a naive
/// one is read as UTC (the server's zone is part of the measured offset).
pub(super) fn parse_iso_s(s: &str) -> Option<f64> {
    let utc = match chrono::DateTime::parse_from_rfc3339(s) {
        Ok(t) => t.naive_utc(),
        Err(_) => ["%Y-%m-%dT%H:%M:%S%.f", "%Y-%m-%d %H:%M:%S%.f"]
            .iter()
            .find_map(|f| chrono::NaiveDateTime::parse_from_str(s, f).ok())?,
    };
    let t = utc.and_utc();
    Some(t.timestamp() as f64 + f64::from(t.timestamp_subsec_nanos()) * 1e-9)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;

    #[test]
    fn iso_times_read_as_seconds_since_1970() {
        assert_eq!(parse_iso_s("1970-01-01T00:00:00"), Some(0.0));
        assert_eq!(parse_iso_s("2000-03-01T00:00:00Z"), Some(951_868_800.0));
        let naive = parse_iso_s("2026-12-15T19:22:23.250000").unwrap();
        assert!((naive - 1_797_362_543.25).abs() < 1e-6, "{naive}");
        assert_eq!(
            parse_iso_s("2026-12-15T20:22:23.25+01:00"),
            parse_iso_s("2026-12-15T19:22:23.25Z")
        );
        for bad in ["", "2026-13-01T00:00:00", "yesterday", "2026-12-15"] {
            assert_eq!(parse_iso_s(bad), None, "{bad}");
        }
    }

    #[test]
    fn the_server_clock_offset_is_the_median_of_its_samples() {
        let c = ServerClock::default();
        assert_eq!(c.offset_s(), None);
        for (server, local) in [(3600.5, 0.0), (3700.4, 100.0), (9999.0, 200.0)] {
            c.add(server, local);
        }
        assert_eq!(c.offset_s(), Some(3600.5), "the outlier does not move it");
        let unix = c.to_unix_s("1970-01-01T01:00:10.5").unwrap();
        assert!((unix - 10.0).abs() < 1e-9, "{unix}");
    }
}

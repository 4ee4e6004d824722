//! An action (v2) or action invocation (v3): its status, output, log and links, read the same
//! way whichever server wrote it.

// The connection's imports and helpers, shared by its parts.
#[allow(clippy::wildcard_imports)]
use super::*;

/// An action (v2) or action invocation (v3), as both servers describe it.
#[derive(Debug, Clone, Deserialize)]
pub(super) struct Invocation {
    pub(super) id: Value,
    pub(super) status: String,
    #[serde(default)]
    pub(super) href: Option<String>,
    #[serde(default)]
    pub(super) output: Option<Value>,
    /// v3: `LogRecordModel`s (`{message, levelname, levelno, …}`); v2: whatever it logged.
    #[serde(default)]
    pub(super) log: Vec<Value>,
    /// v3 timestamps: naive local time of the server, ISO 8601.
    #[serde(default, rename = "timeRequested")]
    pub(super) time_requested: Option<String>,
    #[serde(default, rename = "timeStarted")]
    pub(super) time_started: Option<String>,
    #[serde(default, rename = "timeCompleted")]
    pub(super) time_completed: Option<String>,
    /// v2: `{"self": {"href": …}}`; v3: a list of `{rel, href}`.
    #[serde(default)]
    pub(super) links: Option<Value>,
}

impl Invocation {
    pub(super) fn finished(&self) -> bool {
        matches!(self.status.as_str(), "completed" | "cancelled" | "error")
    }

    /// What went wrong, in the server's words: its error log lines, else its last log line, else
    /// the output.
    pub(super) fn failure(&self) -> String {
        let message = |v: &Value| {
            v.get("message")
                .and_then(Value::as_str)
                .map(str::to_owned)
                .or_else(|| v.as_str().map(str::to_owned))
        };
        let errors: Vec<String> = self
            .log
            .iter()
            .filter(|v| v.get("levelno").and_then(Value::as_i64).unwrap_or(40) >= 40)
            .filter_map(message)
            .collect();
        if !errors.is_empty() {
            return errors.join("; ");
        }
        if let Some(last) = self.log.last().and_then(message) {
            return last;
        }
        match &self.output {
            Some(Value::String(s)) => s.clone(),
            Some(Value::Null) | None => "the server gave no reason".into(),
            Some(other) => other.to_string(),
        }
    }

    /// Where the invocation says it lives: `href`, else `links.self.href` (v2) or the `self`
    /// link (v3).
    pub(super) fn self_link(&self) -> Option<String> {
        if let Some(h) = &self.href {
            return Some(h.clone());
        }
        match self.links.as_ref()? {
            Value::Object(m) => m.get("self")?.get("href")?.as_str().map(str::to_owned),
            Value::Array(a) => a
                .iter()
                .find(|l| l.get("rel").and_then(Value::as_str) == Some("self"))?
                .get("href")?
                .as_str()
                .map(str::to_owned),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;

    #[test]
    fn failures_and_refusals_carry_the_servers_own_words() {
        let inv: Invocation = serde_json::from_value(json!({
            "id": "x", "status": "error", "output": null,
            "log": [
                {"message": "starting", "levelname": "INFO", "levelno": 20},
                {"message": "motor stalled", "levelname": "ERROR", "levelno": 40},
            ],
            "links": [{"rel": "self", "href": "http://pi:5000/action_invocations/x"}],
        }))
        .unwrap();
        assert_eq!(inv.failure(), "motor stalled");
        assert_eq!(
            inv.self_link().as_deref(),
            Some("http://pi:5000/action_invocations/x")
        );
        let v2: Invocation = serde_json::from_value(json!({
            "id": 3, "status": "error", "output": "no camera",
            "links": {"self": {"href": "/api/v2/actions/3"}},
        }))
        .unwrap();
        assert_eq!(v2.failure(), "no camera");
        assert_eq!(v2.self_link().as_deref(), Some("/api/v2/actions/3"));
        let detail = br#"{"detail":[{"type":"extra_forbidden","loc":["body","resize"],"msg":"Extra inputs are not permitted"}]}"#;
        let e = refusal(
            "/camera/capture_jpeg",
            reqwest::StatusCode::UNPROCESSABLE_ENTITY,
            detail,
        );
        let text = e.to_string();
        assert!(
            text.contains("/camera/capture_jpeg")
                && text.contains("422")
                && text.contains("resize")
                && text.contains("Extra inputs are not permitted"),
            "{text}"
        );
        let e = refusal(
            "/x",
            reqwest::StatusCode::NOT_FOUND,
            br#"{"detail":"No action invocation found"}"#,
        );
        assert!(e.to_string().ends_with("No action invocation found"), "{e}");
    }
}

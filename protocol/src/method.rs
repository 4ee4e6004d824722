//! What a scan does at each site and what it keeps: the focus [`Method`] and the [`SavePolicy`],
//! the one definition the server's validation, the web form, the OpenAPI document and the agent
//! all use.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// A focus method a scan runs at every site.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Fast JPEG autofocus then a plain stack (the paper's historical data).
    Plain,
    /// The paper's smart stack, no improvements.
    SmartPaper,
    /// bloodscan's smart stack: the paper's plus every improvement.
    Smart,
}

impl Method {
    /// Every method, best first (the order the web form offers them).
    pub const ALL: [Method; 3] = [Method::Smart, Method::SmartPaper, Method::Plain];

    /// The stable name, as on the wire.
    pub fn name(self) -> &'static str {
        match self {
            Method::Plain => "plain",
            Method::SmartPaper => "smart-paper",
            Method::Smart => "smart",
        }
    }

    /// The names of every method, comma-separated (for messages).
    pub fn names() -> String {
        Method::ALL.map(Method::name).join(", ")
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A name that is no [`Method`] or [`SavePolicy`]; its message names the value and what is allowed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnknownName(pub String);

impl fmt::Display for UnknownName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for UnknownName {}

impl FromStr for Method {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, UnknownName> {
        Method::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| UnknownName(format!("unknown method `{s}`: use {}", Method::names())))
    }
}

/// Which stills of a site's final stack are kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum SavePolicy {
    /// Every image of the final stack.
    All,
    /// The focused image and `plus_minus` either side (at most [`SavePolicy::MAX_PLUS_MINUS`]).
    Focused {
        /// Images kept either side of the focused one.
        plus_minus: u32,
    },
}

impl SavePolicy {
    /// Most images kept either side of the focused one (a 31-image stack's half).
    pub const MAX_PLUS_MINUS: u32 = 15;

    /// Whether stack image `i` (of the final stack) is kept when the focused one is `focused`.
    pub fn keeps(self, i: usize, focused: Option<usize>) -> bool {
        match (self, focused) {
            (SavePolicy::All, _) => true,
            (SavePolicy::Focused { plus_minus }, Some(f)) => i.abs_diff(f) <= plus_minus as usize,
            (SavePolicy::Focused { .. }, None) => false,
        }
    }
}

impl fmt::Display for SavePolicy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SavePolicy::All => f.write_str("all"),
            SavePolicy::Focused { plus_minus: 0 } => f.write_str("focused"),
            SavePolicy::Focused { plus_minus } => write!(f, "focused:{plus_minus}"),
        }
    }
}

impl FromStr for SavePolicy {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, UnknownName> {
        let max = SavePolicy::MAX_PLUS_MINUS;
        let bad = || {
            UnknownName(format!(
                "save policy `{s}`: use all, focused or focused:K (K ≤ {max})"
            ))
        };
        match s.split_once(':') {
            None if s == "all" => Ok(SavePolicy::All),
            None if s == "focused" => Ok(SavePolicy::Focused { plus_minus: 0 }),
            // Canonical digits only (no sign, no leading zero), so one policy has one spelling.
            Some(("focused", k)) => match k.parse::<u32>() {
                Ok(plus_minus) if plus_minus <= max && k == plus_minus.to_string() => {
                    Ok(SavePolicy::Focused { plus_minus })
                }
                _ => Err(bad()),
            },
            _ => Err(bad()),
        }
    }
}

impl TryFrom<String> for SavePolicy {
    type Error = UnknownName;
    fn try_from(s: String) -> Result<Self, UnknownName> {
        s.parse()
    }
}

impl From<SavePolicy> for String {
    fn from(p: SavePolicy) -> String {
        p.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn methods_round_trip_by_name_and_json() {
        for m in Method::ALL {
            assert_eq!(m.name().parse::<Method>(), Ok(m));
            let json = serde_json::to_string(&m).unwrap_or_default();
            assert_eq!(json, format!("\"{}\"", m.name()));
        }
        let err = "guess".parse::<Method>().err().map(|e| e.0);
        assert_eq!(
            err.as_deref(),
            Some("unknown method `guess`: use smart, smart-paper, plain")
        );
    }

    #[test]
    fn save_policies_parse_within_their_limit_only() {
        assert_eq!("all".parse(), Ok(SavePolicy::All));
        assert_eq!("focused".parse(), Ok(SavePolicy::Focused { plus_minus: 0 }));
        assert_eq!(
            "focused:15".parse(),
            Ok(SavePolicy::Focused { plus_minus: 15 })
        );
        for bad in [
            "focused:16",
            "focused:",
            "focused:+1",
            "focused:-1",
            "some",
            "all:1",
            "",
        ] {
            assert!(bad.parse::<SavePolicy>().is_err(), "{bad}");
        }
        for p in [SavePolicy::All, SavePolicy::Focused { plus_minus: 3 }] {
            let json = serde_json::to_string(&p).unwrap_or_default();
            assert_eq!(serde_json::from_str::<SavePolicy>(&json).ok(), Some(p));
        }
        assert!(serde_json::from_str::<SavePolicy>("\"focused:99\"").is_err());
    }

    #[test]
    fn the_schema_pattern_accepts_exactly_what_parses() {
        let api = include_str!("api.rs");
        let start = api.find("pattern = \"").map(|i| i + 11).unwrap_or_default();
        let len = api[start..].find('"').unwrap_or_default();
        let pattern = regex::Regex::new(&api[start..start + len]).ok();
        let pattern = pattern
            .as_ref()
            .map(|p| p.as_str().to_string())
            .unwrap_or_default();
        assert!(
            pattern.starts_with('^'),
            "no pattern found in api.rs: {pattern:?}"
        );
        let re = regex::Regex::new(&pattern).ok();
        let mut cases: Vec<String> = (0..=99).map(|k| format!("focused:{k}")).collect();
        cases.extend(["all", "focused", "focused:", "focused:007", "all:1", "x"].map(String::from));
        for s in cases {
            let by_pattern = re.as_ref().is_some_and(|re| re.is_match(&s));
            assert_eq!(by_pattern, s.parse::<SavePolicy>().is_ok(), "{s}");
        }
    }

    #[test]
    fn focused_keeps_its_neighbours() {
        let p = SavePolicy::Focused { plus_minus: 1 };
        let kept: Vec<usize> = (0..9).filter(|&i| p.keeps(i, Some(4))).collect();
        assert_eq!(kept, vec![3, 4, 5]);
        assert!(!p.keeps(4, None));
        assert!(SavePolicy::All.keeps(8, None));
    }
}

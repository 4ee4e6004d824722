//! The scenario suite: every `*.toml` of a directory (the repository's is `sim/scenarios/`)
//! evaluated with one method and seed, one row per scenario in one table, so a change to the
//! procedures is judged on every slide and camera at once.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::evaluate::{self, EvalMethod, EvaluateError, StackShape, Summary, Via};
use crate::scenario::{SampleKind, Scenario};

/// The suite's scenarios: every `*.toml` in `dir`, by name.
pub fn scenarios(dir: &Path) -> Result<Vec<(String, Scenario)>, EvaluateError> {
    let read =
        |e: std::io::Error| EvaluateError::Invalid(format!("--suite {}: {e}", dir.display()));
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(read)?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    paths.sort();
    if paths.is_empty() {
        return Err(EvaluateError::Invalid(format!(
            "--suite {}: no *.toml scenarios in it",
            dir.display()
        )));
    }
    paths
        .into_iter()
        .map(|p| {
            let name = p
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let scenario = Scenario::load(&p).map_err(|e| EvaluateError::Invalid(e.to_string()))?;
            Ok((name, scenario))
        })
        .collect()
}

/// One scenario's line of the table.
#[derive(Debug, Clone, Serialize)]
pub struct SuiteRow {
    /// The scenario's file name without `.toml`.
    pub scenario: String,
    /// Whether the slide holds a sample (the targets differ for an empty one).
    pub has_sample: bool,
    /// Its evaluation.
    pub summary: Summary,
}

/// Evaluates `method` on every scenario of `dir` over `sites` sites of stacks of `shape` from
/// `seed`, writing each one's `stacks.csv`, `summary.json` and `diagnostics.jsonl` under
/// `out/NAME/`; `progress(scenario, done, total)`.
pub fn run(
    dir: &Path,
    method: EvalMethod,
    sites: usize,
    seed: u64,
    shape: StackShape,
    out: &Path,
    mut progress: impl FnMut(&str, usize, usize),
) -> Result<Vec<SuiteRow>, EvaluateError> {
    let mut rows = Vec::new();
    for (name, scenario) in scenarios(dir)? {
        let (stacks, diags, summary) = evaluate::evaluate_via(
            &scenario,
            method,
            sites,
            seed,
            shape,
            Via::Direct,
            |done, total| progress(&name, done, total),
        )?;
        evaluate::write(&out.join(&name), &stacks, &diags, &summary)?;
        rows.push(SuiteRow {
            has_sample: scenario.sample.kind != SampleKind::Empty,
            scenario: name,
            summary,
        });
    }
    Ok(rows)
}

/// The table as Markdown: centred (central three), exact centre, p95 and max true error,
/// unflagged misses, stacks accepted with every image out of focus, flagged, failed, no-sample
/// sites, modelled minutes per 10 × 10 scan and per site.
pub fn table(rows: &[SuiteRow]) -> String {
    let mut t = String::from(
        "| scenario | centred | exact centre | p95 µm | max µm | unflagged | accepted out of focus | flagged | failed | no sample | min/scan | s/site | xy · sweeps · stills · z moves · other s |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let s = &r.summary;
        let _ = writeln!(
            t,
            "| {} | {:.1} % | {:.1} % | {} | {} | {} | {} | {} | {} | {} | {:.1} | {:.1} | {:.1} · {:.1} · {:.1} · {:.1} · {:.1} |",
            r.scenario,
            100.0 * s.central_three_fraction,
            100.0 * s.exact_centre_fraction,
            um(s.focus_error_um.p95),
            um(s.focus_error_um.max),
            s.unflagged_misses,
            s.accepted_out_of_focus,
            s.flagged,
            s.failed,
            s.no_sample,
            s.modelled_min_per_10x10_scan,
            s.modelled_s_per_site,
            s.time_per_site.xy_move_s,
            s.time_per_site.sweeps_s,
            s.time_per_site.stills_s,
            s.time_per_site.z_moves_s,
            s.time_per_site.other_s + s.time_per_site.decisions_s,
        );
    }
    t
}

/// A µm figure, or a dash where no image was chosen.
fn um(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.2}")
    } else {
        "–".into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_repositorys_suite_loads_and_names_its_scenarios() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios");
        let all = scenarios(&dir).unwrap_or_else(|e| panic!("{e}"));
        let names: Vec<&str> = all.iter().map(|(n, _)| n.as_str()).collect();
        for expected in [
            "default",
            "capture-failures-2",
            "capture-failures-5",
            "capture-failures-10",
            "dim-noisy",
            "worn-stage",
            "drift-tilt",
            "dry-40x",
            "thin-smear",
            "beads",
            "empty",
            "edge",
            "few-frames",
            "weak-stain-mild",
            "weak-stain",
            "weak-stain-strong",
            "misstated-step",
            "short-working-distance",
            "cheap-stream",
        ] {
            assert!(
                names.contains(&expected),
                "{expected} missing from {names:?}"
            );
        }
    }

    #[test]
    fn an_empty_directory_is_a_clear_error() {
        let dir = std::env::temp_dir().join(format!("bloodscan-suite-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{e}"));
        let err = scenarios(&dir)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("no *.toml scenarios"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}

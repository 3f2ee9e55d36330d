//! The stage catalogue: every correction stage, in the order they run. The command line's
//! `--stages` and help, the app's buttons, batch runs and a cluster's phases all read this
//! list; none names a stage.
//!
//! Adding a stage: a file here with its descriptor (`pub static STAGE: Stage`, see
//! [`crate::engine::stage`]) and its algorithm, its `mod` line below and its entry in
//! [`CATALOGUE`] (and, if it writes a new kind of fill, a new `FillMethod` code in
//! `model/provenance.rs`).

pub mod between;
pub mod body;
pub mod clamp;
pub mod learned;
pub mod local;
pub mod outlier;
pub mod pca;
pub mod posture;
pub mod spike;
pub mod within;

use super::stage::Stage;

/// Every stage, in run order.
pub static CATALOGUE: &[&Stage] = &[
    &spike::STAGE,
    &local::STAGE,
    &within::STAGE,
    &between::BETWEEN,
    &between::ACROSS,
    &body::STAGE,
    &outlier::STAGE,
    &posture::STAGE,
    &pca::STAGE,
    &learned::STAGE,
    &clamp::STAGE,
];

/// The stage named `name`.
pub fn find(name: &str) -> Option<&'static Stage> {
    CATALOGUE.iter().copied().find(|s| s.name == name)
}

/// The stages' names, comma-separated (for help and error texts).
pub fn names() -> String {
    CATALOGUE
        .iter()
        .map(|s| s.name)
        .collect::<Vec<_>>()
        .join(", ")
}

fn position(stage: &Stage) -> usize {
    CATALOGUE
        .iter()
        .position(|s| s.name == stage.name)
        .unwrap_or(usize::MAX)
}

/// A plan from a comma-separated list ("within,between", or "all"), in run order whatever
/// the order given, each stage once.
pub fn parse_list(text: &str) -> Result<Vec<&'static Stage>, String> {
    let mut out: Vec<&'static Stage> = Vec::new();
    for word in text.split(',').map(str::trim).filter(|w| !w.is_empty()) {
        if word == "all" {
            out.extend(CATALOGUE.iter().copied());
            continue;
        }
        out.push(
            find(word).ok_or_else(|| format!("unknown stage \"{word}\" ({}, or all)", names()))?,
        );
    }
    out.sort_by_key(|s| position(s));
    out.dedup_by_key(|s| s.name);
    if out.is_empty() {
        return Err("no stage given".into());
    }
    Ok(out)
}

/// The stages in run order up to and including `last`.
pub fn up_to(last: &Stage) -> Vec<&'static Stage> {
    CATALOGUE[..=position(last).min(CATALOGUE.len() - 1)].to_vec()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::FillMethod;

    #[test]
    fn lists_parse_into_run_order_and_errors_name_the_stages() {
        let plan = parse_list("pca, within,between,pca").unwrap();
        let got: Vec<&str> = plan.iter().map(|s| s.name).collect();
        assert_eq!(got, ["within", "between", "pca"]);
        assert_eq!(parse_list("all").unwrap().len(), CATALOGUE.len());
        let e = parse_list("within,rigid").unwrap_err();
        assert!(e.contains("\"rigid\"") && e.contains(&names()), "{e}");
        assert!(parse_list(" , ").is_err());
        let upto: Vec<&str> = up_to(&posture::STAGE).iter().map(|s| s.name).collect();
        assert_eq!(
            upto,
            [
                "spike", "local", "within", "between", "across", "body", "outlier", "posture"
            ]
        );
    }

    #[test]
    fn every_stage_is_named_once_and_every_fill_method_is_written_by_a_stage() {
        let mut all: Vec<&str> = CATALOGUE.iter().map(|s| s.name).collect();
        all.sort();
        all.dedup();
        assert_eq!(all.len(), CATALOGUE.len());
        for m in FillMethod::ALL {
            assert!(
                CATALOGUE.iter().any(|s| s.writes.contains(&m)),
                "no stage writes {}",
                m.name()
            );
        }
        let sections = [
            "spike", "local", "rigid", "distance", "body", "posture", "learned", "clamp",
            "expected",
        ];
        for s in CATALOGUE {
            assert!(!s.help.is_empty() && !s.title.is_empty(), "{}", s.name);
            assert!(s.params.iter().all(|p| sections.contains(p)), "{}", s.name);
        }
    }
}

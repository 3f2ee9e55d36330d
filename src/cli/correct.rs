//! `mocapfix correct INPUTS`: the stages over the blocks of one or more subjects, stored,
//! with a report on the terminal and as JSON.

use super::{LoadArgs, print_stdout, write_json};
use anyhow::Result;
use mocapfix::engine::stage::Stage;
use mocapfix::workflow::correct::{CorrectOptions, Corrected, correct};
use mocapfix::workflow::report::{correct_json, text};
use mocapfix::workflow::{Output, study};
use std::path::PathBuf;

pub(super) struct Args {
    pub inputs: Vec<PathBuf>,
    pub load: LoadArgs,
    pub plan: Vec<&'static Stage>,
    pub output: Output,
    pub report: Option<PathBuf>,
    pub backup: bool,
    pub save_learned: Option<PathBuf>,
    pub overrides: mocapfix::model::ParamOverrides,
}

pub(super) fn run(args: &Args) -> Result<()> {
    let study = study::from_inputs(&args.inputs)?;
    let opts = CorrectOptions {
        load: args.load.options()?,
        model: args.load.model()?,
        plan: args.plan.clone(),
        output: args.output.clone(),
        backup: args.backup,
        save_networks: args.save_learned.clone(),
        overrides: args.overrides.clone(),
    };
    let done = correct(&study, &opts, &super::Interruptible)?;
    for note in &done.notes {
        eprintln!("note: {note}");
    }
    for path in &done.networks {
        eprintln!("saved {}", path.display());
    }
    print_stdout(&text(&done.report, &done.run, &done.at))?;
    if let Some(path) = &args.report {
        write_json(
            path,
            &correct_json(&done.report, &Corrected::inputs(&study)),
        )?;
    }
    Ok(())
}

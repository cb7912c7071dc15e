//! Records full-length reference trials (no early exit) for designing the early exit offline:
//! one JSON line per grasp with its outcome and its object's mean centre of mass over every
//! 50 ms of the load. The trials use the seeds of `transgrasp trial --seed SEED`, so the
//! outcomes match its `--full-length` run grasp for grasp.
//!
//! Run: `cargo run --release -p transgrasp --example rest_traces -- MESH GRASPS SEED OUT.jsonl`
//! (used for the chattering-in-place test of `transgrasp_sim::trial`, docs/MEASUREMENTS.md
//! issue 3).

use std::io::Write;
use std::path::Path;

use rayon::prelude::*;
use transgrasp::grasps_file::GraspsFile;
use transgrasp::label::{load_object_mesh, to_sim_pose};
use transgrasp::mesh::UpAxis;
use transgrasp_sim::trial::{TrialPhase, trial_seed};
use transgrasp_sim::{
    DecompositionCache, PreparedObject, Protocol, TrialSettings, VhacdSettings, run_trial_traced,
};

/// Steps averaged into one recorded mean: 50 ms at the default 1/240 s step.
const PER_BLOCK: usize = 12;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let [_, mesh, grasps, seed, out] = args.as_slice() else {
        anyhow::bail!("usage: rest_traces MESH GRASPS SEED OUT.jsonl");
    };
    let (mesh, _) = load_object_mesh(Path::new(mesh), UpAxis::Z).map_err(anyhow::Error::msg)?;
    let file = GraspsFile::read(Path::new(grasps))?;
    let seed: u64 = seed.parse()?;
    let object =
        PreparedObject::new(mesh, &VhacdSettings::default(), &DecompositionCache::in_memory())?;
    let gripper = transgrasp::gripper::load(&file.header.gripper).map_err(anyhow::Error::msg)?;
    let settings = TrialSettings { early_exit: false, ..TrialSettings::default() };
    let rows: Vec<anyhow::Result<String>> = file
        .grasps
        .par_iter()
        .enumerate()
        .map(|(i, rec)| {
            let pose = to_sim_pose(&rec.to_pose());
            let mut means: Vec<String> = Vec::new();
            let mut sum = [0f32; 3];
            let mut n = 0;
            let outcome = run_trial_traced(
                &object,
                &gripper.geometry,
                &pose,
                &Protocol::reference(),
                &settings,
                trial_seed(seed, i as u64),
                &mut |s| {
                    if s.phase != TrialPhase::Load {
                        return;
                    }
                    for (acc, c) in sum.iter_mut().zip(s.object_com) {
                        *acc += c;
                    }
                    n += 1;
                    if n == PER_BLOCK {
                        let [x, y, z] = sum.map(|c| c / PER_BLOCK as f32);
                        means.push(format!("[{x:.6},{y:.6},{z:.6}]"));
                        sum = [0.0; 3];
                        n = 0;
                    }
                },
            )?;
            Ok(format!(
                "{{\"i\":{i},\"success\":{},\"reason\":\"{}\",\"disp\":{},\"blocks\":[{}]}}",
                outcome.success,
                outcome.reason.name(),
                outcome.displacement_m,
                means.join(",")
            ))
        })
        .collect();
    let mut f = std::io::BufWriter::new(std::fs::File::create(out)?);
    for row in rows {
        writeln!(f, "{}", row?)?;
    }
    Ok(())
}

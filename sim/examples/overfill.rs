//! How much an object's convex decomposition fills what is empty: for each OBJ given, the
//! number of convex parts and the share of points 0.5-3 mm outside the surface (one per vertex,
//! along its normal) that lie inside a part, and the collider `PreparedObject::new` chooses.
//!
//! Run: `cargo run --release -p transgrasp-sim --example overfill -- A.obj [B.obj ...]`.

use transgrasp_sim::bus::cli::load_obj;
use transgrasp_sim::decompose::default_cache_dir;
use transgrasp_sim::{DecompositionCache, PreparedObject, VhacdSettings};

fn main() -> Result<(), String> {
    let cache = default_cache_dir()
        .map_or_else(DecompositionCache::in_memory, DecompositionCache::with_dir);
    println!("| mesh | triangles | parts | 0.5 mm | 1 mm | 2 mm | 3 mm | collider |");
    println!("| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |");
    for path in std::env::args().skip(1) {
        let mesh = load_obj(std::path::Path::new(&path))?;
        let triangles = mesh.triangles.len();
        let object = PreparedObject::new(mesh, &VhacdSettings::default(), &cache)
            .map_err(|e| format!("{path}: {e}"))?;
        let at = |mm: f32| object.convex_overfill_at(mm * 1e-3);
        println!(
            "| {path} | {triangles} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {} |",
            object.decomposition().hulls.len(),
            at(0.5),
            at(1.0),
            at(2.0),
            at(3.0),
            object.collider().name()
        );
    }
    Ok(())
}

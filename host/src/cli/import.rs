//! `transgrasp shapes import --category mug MESH... --out DIR [--up z|y]`: brings users' meshes
//! (scans, ShapeNet-style OBJ folders) into the project: loads OBJ / STL / PLY, welds coincident
//! vertices, drops degenerate triangles, reports open or non-manifold meshes, moves each mesh
//! into the object frame (z up, centred on the bounding box) and writes `DIR/<name>.obj` and
//! `DIR/manifest.json` (source, transform, size, cleaning figures and topology report per mesh).
//!
//! A folder argument is searched recursively for .obj, .stl and .ply files (sorted, so the
//! output does not depend on the file system's order). A mesh that cannot be used stops the
//! import with an error naming the file (exit code 2), unless `--skip-bad` is given.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;

use super::BadInput;
use crate::mesh::{
    CleanStats, MeshReport, ObjectFrame, UpAxis, clean_mesh, load_mesh, save_mesh, to_object_frame,
};

/// Arguments of `transgrasp shapes import`.
#[derive(Debug, clap::Args)]
pub struct ImportArgs {
    /// Category name for the manifest (mug, bottle, bowl, or any new category: lowercase
    /// letters, digits, '_' and '-').
    #[arg(long)]
    pub category: String,
    /// Mesh files (.obj, .stl, .ply) or folders searched recursively for them.
    #[arg(required = true)]
    pub meshes: Vec<PathBuf>,
    /// Output folder (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// The up axis of the files: z (scans, this project) or y (ShapeNet and most OBJ exports).
    #[arg(long, default_value = "z", value_parser = parse_up)]
    pub up: UpAxis,
    /// Report unusable meshes and go on instead of stopping.
    #[arg(long)]
    pub skip_bad: bool,
}

fn parse_up(s: &str) -> Result<UpAxis, String> {
    match s.to_ascii_lowercase().as_str() {
        "z" => Ok(UpAxis::Z),
        "y" => Ok(UpAxis::Y),
        _ => Err(format!("{s:?} is not an up axis: use z or y")),
    }
}

/// One imported mesh in the manifest.
#[derive(Debug, Clone, Serialize)]
pub struct ImportedMesh {
    /// Output name (file stem of the written OBJ).
    pub name: String,
    /// The file it came from.
    pub source: PathBuf,
    /// File frame -> object frame, and size.
    pub frame: ObjectFrame,
    /// What welding and cleaning changed.
    pub clean: CleanStats,
    /// Topology after cleaning.
    pub report: MeshReport,
    /// Closed and edge-manifold after welding.
    pub watertight: bool,
    /// Consistently oriented with positive volume.
    pub outward: bool,
}

/// The manifest of an import.
#[derive(Debug, Clone, Serialize)]
pub struct ImportManifest {
    /// Category name.
    pub category: String,
    /// Up axis of the files.
    pub up: UpAxis,
    /// The meshes.
    pub meshes: Vec<ImportedMesh>,
    /// Files that could not be used (with `--skip-bad`), with the reason.
    pub skipped: Vec<(PathBuf, String)>,
}

/// Collects the mesh files named by `inputs` (files as given, folders recursively, sorted).
pub fn collect_mesh_files(inputs: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
        let mut entries: Vec<PathBuf> =
            std::fs::read_dir(dir)?.map(|e| e.map(|e| e.path())).collect::<Result<_, _>>()?;
        entries.sort();
        for p in entries {
            if p.is_dir() {
                walk(&p, out)?;
            } else if p
                .extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "obj" | "stl" | "ply"))
            {
                out.push(p);
            }
        }
        Ok(())
    }
    let mut files = Vec::new();
    for input in inputs {
        if input.is_dir() {
            let before = files.len();
            walk(input, &mut files)
                .with_context(|| format!("cannot list folder {}", input.display()))?;
            if files.len() == before {
                return Err(BadInput(format!(
                    "folder {} holds no .obj, .stl or .ply file; pass mesh files or a folder of them",
                    input.display()
                ))
                .into());
            }
        } else {
            files.push(input.clone());
        }
    }
    Ok(files)
}

/// An output name for `file` found under `root` (ShapeNet's `<id>/models/model_normalized.obj`
/// becomes `<id>`): the relative path without extension, `models` folders and `model*` stems,
/// joined with '_' and restricted to safe characters.
fn output_name(file: &Path, root: Option<&Path>) -> String {
    let rel = root
        .and_then(|r| file.strip_prefix(r).ok())
        .unwrap_or_else(|| Path::new(file.file_name().unwrap_or_default()));
    let mut parts: Vec<String> =
        rel.with_extension("").iter().map(|c| c.to_string_lossy().into_owned()).collect();
    if parts.len() > 1 {
        parts.retain(|p| p != "models");
        if parts.len() > 1 && parts.last().is_some_and(|s| s.starts_with("model")) {
            parts.pop();
        }
    }
    let name: String = parts
        .join("_")
        .chars()
        .map(
            |c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' { c } else { '_' },
        )
        .collect();
    if name.is_empty() { "mesh".into() } else { name }
}

/// Imports one mesh: load, clean, report, object frame.
pub fn import_one(
    path: &Path,
    up: UpAxis,
) -> anyhow::Result<(crate::mesh::TriMesh, ObjectFrame, CleanStats, MeshReport)> {
    let raw = load_mesh(path).map_err(|e| BadInput(e.to_string()))?;
    let (clean, stats) = clean_mesh(&raw, path).map_err(|e| BadInput(e.to_string()))?;
    let (object, frame) = to_object_frame(&clean, up, path).map_err(|e| BadInput(e.to_string()))?;
    let report = MeshReport::of(&object);
    Ok((object, frame, stats, report))
}

/// Runs `transgrasp shapes import`.
pub fn run(args: ImportArgs) -> anyhow::Result<()> {
    let category = args.category.to_ascii_lowercase();
    if category.is_empty()
        || !category.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    {
        return Err(BadInput(format!(
            "--category {:?} is not a category name: use lowercase letters, digits, '_' or '-' (e.g. mug)",
            args.category
        ))
        .into());
    }
    let files = collect_mesh_files(&args.meshes)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create output folder {}", args.out.display()))?;
    let mut manifest =
        ImportManifest { category, up: args.up, meshes: Vec::new(), skipped: Vec::new() };
    let mut names = std::collections::BTreeSet::new();
    for file in &files {
        let root =
            args.meshes.iter().find(|r| r.is_dir() && file.starts_with(r)).map(PathBuf::as_path);
        let (object, frame, clean, report) = match import_one(file, args.up) {
            Ok(x) => x,
            Err(e) if args.skip_bad => {
                eprintln!("skipped: {}", super::error_report(&e));
                manifest.skipped.push((file.clone(), super::error_report(&e)));
                continue;
            }
            Err(e) => return Err(e),
        };
        let mut name = output_name(file, root);
        let base = name.clone();
        let mut k = 2;
        while !names.insert(name.clone()) {
            name = format!("{base}_{k}");
            k += 1;
        }
        save_mesh(&object, args.out.join(format!("{name}.obj")))?;
        let watertight = report.is_watertight();
        let outward = report.is_outward();
        println!(
            "{name}: {} -> {} vertices after welding, {} triangles, {}, {} boundary / {} non-manifold edges, {} component(s), size {:.4} m",
            clean.vertices_before,
            clean.vertices_after,
            clean.triangles_after,
            if watertight { "watertight" } else { "open" },
            report.boundary_edges,
            report.non_manifold_edges,
            report.components,
            frame.size
        );
        if !report.is_consistently_oriented() || report.signed_volume <= 0.0 {
            eprintln!(
                "warning: {name}: {} inconsistently oriented edges, signed volume {:.3e} m^3: the SDF sign follows the orientation",
                report.inconsistent_edges, report.signed_volume
            );
        }
        manifest.meshes.push(ImportedMesh {
            name,
            source: file.clone(),
            frame,
            clean,
            report,
            watertight,
            outward,
        });
    }
    if manifest.meshes.is_empty() {
        return Err(BadInput("no mesh could be imported (see the messages above)".into()).into());
    }
    let json = serde_json::to_string_pretty(&manifest)?;
    let path = args.out.join("manifest.json");
    std::fs::write(&path, json + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    println!("imported {} mesh(es) into {}", manifest.meshes.len(), args.out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapenet_paths_become_model_ids() {
        let root = Path::new("/data/03797390");
        assert_eq!(
            output_name(Path::new("/data/03797390/abc123/models/model_normalized.obj"), Some(root)),
            "abc123"
        );
        assert_eq!(output_name(Path::new("/x/cup one.stl"), None), "cup_one");
        assert_eq!(output_name(Path::new("/data/03797390/a/b.ply"), Some(root)), "a_b");
    }
}

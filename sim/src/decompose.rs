//! Convex decomposition of an object mesh (parry's VHACD), cached in memory and on disk.
//!
//! A physics engine collides a concave mesh (a mug) through convex parts. VHACD voxelises the
//! mesh at [`VhacdSettings::resolution`] voxels along its longest side, splits the voxel set by
//! planes until every part's concavity (volume of its hull minus its own volume, relative to
//! the whole) is below [`VhacdSettings::concavity`] or [`VhacdSettings::max_convex_hulls`] is
//! reached, then takes the exact convex hull of the mesh triangles inside each part.
//!
//! The decomposition of one mesh takes tens to hundreds of milliseconds, a trial a few
//! milliseconds, so it is computed once: [`DecompositionCache`] keys it by the SHA-256 of the
//! mesh bytes ([`ObjectMesh::identity_bytes`]), the settings and a format version, keeps it in
//! memory (a batch of trials on one mesh decomposes once) and stores it in a directory
//! (`<dir>/<hex key>.hulls`, written atomically) so that later processes reuse it.
//!
//! File format (little-endian): the 8 bytes `TGHULLS1`, the 32-byte key, `u32` hull count,
//! then per hull `u32` vertex count, `u32` triangle count, vertices as 3 x `f32`, triangles as
//! 3 x `u32`. A file that does not parse or whose key differs is recomputed and rewritten.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use rapier3d::math::{Pose, Vector};
use rapier3d::parry::shape::SharedShape;
use rapier3d::parry::transformation::convex_hull;
use rapier3d::parry::transformation::vhacd::{VHACD, VHACDParameters};
use rapier3d::parry::transformation::voxelization::FillMode;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::SimError;
use crate::object::ObjectMesh;

const MAGIC: &[u8; 8] = b"TGHULLS1";
/// Bumped whenever the decomposition or the file layout changes, so stale files are ignored.
const KEY_VERSION: &[u8] = b"transgrasp-sim vhacd v1";

/// The VHACD parameters this crate exposes (the rest are parry's defaults), with the values
/// used for every trial unless a caller overrides them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VhacdSettings {
    /// Voxels along the longest side of the mesh's bounding box. Default 64: about 3 mm voxels
    /// on a 0.2 m mug, enough to keep a 4 mm wall and the handle's hole.
    pub resolution: u32,
    /// Maximum concavity of a part, as a fraction of the mesh's volume. Default 0.01
    /// (parry's). A mesh whose volume is within this fraction of its convex hull's is taken
    /// as one convex part without running VHACD.
    pub concavity: f32,
    /// Maximum number of convex parts. Default 32 (a mug comes out at 10-30 parts).
    pub max_convex_hulls: u32,
    /// Plane search stride (voxels) while choosing cuts. Default 4 (parry's default).
    pub plane_downsampling: u32,
    /// Voxel stride when estimating hulls during the search. Default 4 (parry's default).
    pub convex_hull_downsampling: u32,
}

impl Default for VhacdSettings {
    fn default() -> Self {
        Self {
            resolution: 64,
            concavity: 0.01,
            max_convex_hulls: 32,
            plane_downsampling: 4,
            convex_hull_downsampling: 4,
        }
    }
}

impl VhacdSettings {
    fn validate(&self) -> Result<(), SimError> {
        if !(8..=512).contains(&self.resolution) {
            return Err(SimError::InvalidSettings(format!(
                "VHACD resolution {} outside 8..=512",
                self.resolution
            )));
        }
        if !(self.concavity > 0.0 && self.concavity <= 1.0) {
            return Err(SimError::InvalidSettings(format!(
                "VHACD concavity {} outside (0, 1]",
                self.concavity
            )));
        }
        if self.max_convex_hulls == 0 || self.plane_downsampling == 0 {
            return Err(SimError::InvalidSettings(
                "VHACD max_convex_hulls and plane_downsampling must be at least 1".to_string(),
            ));
        }
        Ok(())
    }

    fn parameters(&self) -> VHACDParameters {
        VHACDParameters {
            resolution: self.resolution,
            concavity: self.concavity,
            max_convex_hulls: self.max_convex_hulls,
            plane_downsampling: self.plane_downsampling,
            convex_hull_downsampling: self.convex_hull_downsampling,
            alpha: 0.05,
            beta: 0.05,
            convex_hull_approximation: true,
            fill_mode: FillMode::FloodFill { detect_cavities: false },
        }
    }

    fn key_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(20);
        out.extend_from_slice(&self.resolution.to_le_bytes());
        out.extend_from_slice(&self.concavity.to_le_bytes());
        out.extend_from_slice(&self.max_convex_hulls.to_le_bytes());
        out.extend_from_slice(&self.plane_downsampling.to_le_bytes());
        out.extend_from_slice(&self.convex_hull_downsampling.to_le_bytes());
        out
    }
}

/// One convex part: the vertices and triangles of its hull, object frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ConvexHull {
    /// Hull vertices (m).
    pub vertices: Vec<[f32; 3]>,
    /// Hull triangles.
    pub triangles: Vec<[u32; 3]>,
}

/// A mesh's convex decomposition.
#[derive(Debug, Clone, PartialEq)]
pub struct ConvexDecomposition {
    /// The SHA-256 key it is cached under.
    pub key: [u8; 32],
    /// The convex parts.
    pub hulls: Vec<ConvexHull>,
}

impl ConvexDecomposition {
    /// The parts as one parry compound shape (each part a convex polyhedron).
    pub fn compound(&self) -> Result<SharedShape, SimError> {
        let mut parts = Vec::with_capacity(self.hulls.len());
        for hull in &self.hulls {
            let points: Vec<Vector> =
                hull.vertices.iter().map(|v| Vector::new(v[0], v[1], v[2])).collect();
            // Rebuilding the hull from its points is robust to a hull mesh that parry would
            // reject as a polyhedron (duplicate or coplanar faces).
            if let Some(shape) = SharedShape::convex_hull(&points) {
                parts.push((Pose::IDENTITY, shape));
            }
        }
        if parts.is_empty() {
            return Err(SimError::Decomposition(
                "VHACD produced no convex part with a volume".to_string(),
            ));
        }
        Ok(SharedShape::compound(parts))
    }

    fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::new();
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&self.key);
        out.extend_from_slice(&(self.hulls.len() as u32).to_le_bytes());
        for hull in &self.hulls {
            out.extend_from_slice(&(hull.vertices.len() as u32).to_le_bytes());
            out.extend_from_slice(&(hull.triangles.len() as u32).to_le_bytes());
            for v in &hull.vertices {
                for c in v {
                    out.extend_from_slice(&c.to_le_bytes());
                }
            }
            for t in &hull.triangles {
                for k in t {
                    out.extend_from_slice(&k.to_le_bytes());
                }
            }
        }
        out
    }

    fn from_bytes(bytes: &[u8], expected_key: &[u8; 32]) -> Option<Self> {
        let mut reader = Reader { bytes, at: 0 };
        if reader.take(8)? != MAGIC {
            return None;
        }
        let key: [u8; 32] = reader.take(32)?.try_into().ok()?;
        if &key != expected_key {
            return None;
        }
        let n_hulls = reader.u32()? as usize;
        let mut hulls = Vec::with_capacity(n_hulls.min(4096));
        for _ in 0..n_hulls {
            let nv = reader.u32()? as usize;
            let nt = reader.u32()? as usize;
            let mut vertices = Vec::with_capacity(nv.min(1 << 20));
            for _ in 0..nv {
                vertices.push([reader.f32()?, reader.f32()?, reader.f32()?]);
            }
            let mut triangles = Vec::with_capacity(nt.min(1 << 20));
            for _ in 0..nt {
                let t = [reader.u32()?, reader.u32()?, reader.u32()?];
                if t.iter().any(|&k| k as usize >= nv) {
                    return None;
                }
                triangles.push(t);
            }
            hulls.push(ConvexHull { vertices, triangles });
        }
        if reader.at != bytes.len() {
            return None;
        }
        Some(Self { key, hulls })
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let end = self.at.checked_add(n)?;
        let slice = self.bytes.get(self.at..end)?;
        self.at = end;
        Some(slice)
    }
    fn u32(&mut self) -> Option<u32> {
        Some(u32::from_le_bytes(self.take(4)?.try_into().ok()?))
    }
    fn f32(&mut self) -> Option<f32> {
        Some(f32::from_le_bytes(self.take(4)?.try_into().ok()?))
    }
}

/// Where a decomposition came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CacheSource {
    /// Found in this process's memory.
    Memory,
    /// Read from the cache directory.
    Disk,
    /// Computed now (and stored).
    Computed,
}

/// The cache key of a mesh decomposed with `settings`.
pub fn decomposition_key(mesh: &ObjectMesh, settings: &VhacdSettings) -> [u8; 32] {
    let mut hasher = Sha256::new();
    hasher.update(KEY_VERSION);
    hasher.update(settings.key_bytes());
    hasher.update(mesh.identity_bytes());
    hasher.finalize().into()
}

/// Runs VHACD on `mesh` (no caching).
pub fn decompose(
    mesh: &ObjectMesh,
    settings: &VhacdSettings,
) -> Result<ConvexDecomposition, SimError> {
    mesh.validate()?;
    settings.validate()?;
    let points = mesh.parry_vertices();
    // A (nearly) convex mesh is its own hull: one part, and VHACD's voxel splits (which cut a
    // box into a dozen slabs) are avoided.
    let (hull_points, hull_triangles) = convex_hull(&points);
    let hull = ObjectMesh {
        vertices: hull_points.iter().map(|p| [p.x, p.y, p.z]).collect(),
        triangles: hull_triangles,
    };
    let hull_volume = hull.volume();
    if hull_volume > 0.0 && mesh.volume() >= (1.0 - settings.concavity) * hull_volume {
        return Ok(ConvexDecomposition {
            key: decomposition_key(mesh, settings),
            hulls: vec![ConvexHull { vertices: hull.vertices, triangles: hull.triangles }],
        });
    }
    let vhacd = VHACD::decompose(&settings.parameters(), &points, &mesh.triangles, true);
    let hulls: Vec<ConvexHull> = vhacd
        .compute_exact_convex_hulls(&points, &mesh.triangles)
        .into_iter()
        .filter(|(v, t)| v.len() >= 4 && !t.is_empty())
        .map(|(v, t)| ConvexHull {
            vertices: v.iter().map(|p| [p.x, p.y, p.z]).collect(),
            triangles: t,
        })
        .collect();
    if hulls.is_empty() {
        return Err(SimError::Decomposition(
            "VHACD found no convex part (is the mesh closed and larger than a voxel?)".to_string(),
        ));
    }
    Ok(ConvexDecomposition { key: decomposition_key(mesh, settings), hulls })
}

/// The default on-disk cache directory: `$TRANSGRASP_CACHE_DIR/vhacd`, else
/// `$XDG_CACHE_HOME/transgrasp/vhacd`, else `$HOME/.cache/transgrasp/vhacd`, else none.
pub fn default_cache_dir() -> Option<PathBuf> {
    let from = |var: &str| std::env::var_os(var).filter(|v| !v.is_empty()).map(PathBuf::from);
    if let Some(dir) = from("TRANSGRASP_CACHE_DIR") {
        return Some(dir.join("vhacd"));
    }
    if let Some(dir) = from("XDG_CACHE_HOME") {
        return Some(dir.join("transgrasp").join("vhacd"));
    }
    from("HOME").map(|home| home.join(".cache").join("transgrasp").join("vhacd"))
}

/// Decompositions in memory and (optionally) in a directory; safe to share between threads.
#[derive(Debug, Default)]
pub struct DecompositionCache {
    dir: Option<PathBuf>,
    memory: Mutex<HashMap<[u8; 32], Arc<ConvexDecomposition>>>,
}

impl DecompositionCache {
    /// A cache in memory only.
    pub fn in_memory() -> Self {
        Self::default()
    }

    /// A cache in memory and in `dir` (created on first store).
    pub fn with_dir(dir: impl Into<PathBuf>) -> Self {
        Self { dir: Some(dir.into()), memory: Mutex::default() }
    }

    /// The cache directory, if any.
    pub fn dir(&self) -> Option<&Path> {
        self.dir.as_deref()
    }

    /// The decomposition of `mesh` with `settings`: from memory, else from disk, else computed
    /// (and stored in both). A cache file that cannot be written is logged and skipped.
    pub fn get_or_compute(
        &self,
        mesh: &ObjectMesh,
        settings: &VhacdSettings,
    ) -> Result<(Arc<ConvexDecomposition>, CacheSource), SimError> {
        let key = decomposition_key(mesh, settings);
        if let Some(found) = self.lock().get(&key) {
            return Ok((found.clone(), CacheSource::Memory));
        }
        let path = self.dir.as_ref().map(|d| d.join(format!("{}.hulls", hex(&key))));
        if let Some(path) = &path
            && let Ok(bytes) = std::fs::read(path)
        {
            if let Some(found) = ConvexDecomposition::from_bytes(&bytes, &key) {
                let found = Arc::new(found);
                self.lock().insert(key, found.clone());
                return Ok((found, CacheSource::Disk));
            }
            tracing::warn!(path = %path.display(), "ignoring a corrupt VHACD cache file");
        }
        let computed = Arc::new(decompose(mesh, settings)?);
        if let Some(path) = &path
            && let Err(err) = write_atomically(path, &computed.to_bytes())
        {
            tracing::warn!(path = %path.display(), %err, "could not store the VHACD cache file");
        }
        self.lock().insert(key, computed.clone());
        Ok((computed, CacheSource::Computed))
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<[u8; 32], Arc<ConvexDecomposition>>> {
        // A panic while holding the lock cannot leave the map inconsistent (inserts are
        // atomic), so a poisoned lock is still usable.
        self.memory.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)?;
    }
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, path)
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch_dir(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("transgrasp-sim-test-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn box_decomposes_into_one_hull_covering_it() {
        let mesh = ObjectMesh::cuboid([0.02, 0.03, 0.04]);
        let d = decompose(&mesh, &VhacdSettings::default()).unwrap();
        assert_eq!(d.hulls.len(), 1);
        let compound = d.compound().unwrap();
        let aabb = compound.compute_local_aabb();
        const AABB_TOLERANCE: f32 = 1e-4;
        assert!((aabb.maxs.x - 0.02).abs() < AABB_TOLERANCE);
        assert!((aabb.mins.z + 0.04).abs() < AABB_TOLERANCE);
    }

    #[test]
    fn cache_hits_memory_then_disk_and_file_round_trips() {
        let dir = scratch_dir("cache");
        let mesh = ObjectMesh::cylinder(0.03, 0.05, 24);
        let settings = VhacdSettings::default();
        let cache = DecompositionCache::with_dir(&dir);
        let (first, src) = cache.get_or_compute(&mesh, &settings).unwrap();
        assert_eq!(src, CacheSource::Computed);
        let (again, src) = cache.get_or_compute(&mesh, &settings).unwrap();
        assert_eq!(src, CacheSource::Memory);
        assert_eq!(first, again);
        let fresh = DecompositionCache::with_dir(&dir);
        let (from_disk, src) = fresh.get_or_compute(&mesh, &settings).unwrap();
        assert_eq!(src, CacheSource::Disk);
        assert_eq!(*from_disk, *first);
        // Other settings are another key.
        let other = VhacdSettings { resolution: 32, ..settings };
        assert_ne!(decomposition_key(&mesh, &other), first.key);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn corrupt_cache_file_is_recomputed() {
        let dir = scratch_dir("corrupt");
        let mesh = ObjectMesh::cuboid([0.02; 3]);
        let settings = VhacdSettings::default();
        let key = decomposition_key(&mesh, &settings);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(format!("{}.hulls", hex(&key))), b"TGHULLS1 truncated").unwrap();
        let cache = DecompositionCache::with_dir(&dir);
        let (_, src) = cache.get_or_compute(&mesh, &settings).unwrap();
        assert_eq!(src, CacheSource::Computed);
        let (_, src) = DecompositionCache::with_dir(&dir).get_or_compute(&mesh, &settings).unwrap();
        assert_eq!(src, CacheSource::Disk);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn bad_settings_are_rejected() {
        let mesh = ObjectMesh::cuboid([0.02; 3]);
        let bad = VhacdSettings { resolution: 2, ..VhacdSettings::default() };
        assert!(matches!(decompose(&mesh, &bad), Err(SimError::InvalidSettings(_))));
    }
}

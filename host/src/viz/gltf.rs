//! glTF 2.0 scene export: the object (or its reconstruction) as a triangle mesh, point clouds as
//! point primitives and every grasp as its gripper (palm and finger boxes), one node each, in a
//! single self-contained `.gltf` file (JSON with the binary buffer embedded as a base64 data URI)
//! that Blender, three.js viewers and most model viewers open.
//!
//! The scene is written in the caller's frame (metres, z up, as everywhere in the project) under
//! a root node that turns z-up into glTF's y-up, so the object stands upright in a viewer.

use std::path::Path;

use serde_json::{Value, json};
use transgrasp_onboard::grasp::GraspPose;
use transgrasp_protocol::gripper::GripperGeometry;

use super::gripper_boxes;
use crate::mesh::TriMesh;

/// Why a scene could not be written.
#[derive(Debug, thiserror::Error)]
#[error("cannot write scene {path}: {source}; check that the folder exists and is writable")]
pub struct GltfWriteError {
    /// The file.
    pub path: String,
    /// The IO error.
    pub source: std::io::Error,
}

/// A scene under construction.
#[derive(Debug, Default)]
pub struct GltfScene {
    buffer: Vec<u8>,
    buffer_views: Vec<Value>,
    accessors: Vec<Value>,
    materials: Vec<Value>,
    meshes: Vec<Value>,
    nodes: Vec<Value>,
}

const FLOAT: u32 = 5126;
const UNSIGNED_INT: u32 = 5125;
const ARRAY_BUFFER: u32 = 34962;
const ELEMENT_ARRAY_BUFFER: u32 = 34963;
const MODE_POINTS: u32 = 0;
const MODE_TRIANGLES: u32 = 4;

impl GltfScene {
    /// An empty scene.
    pub fn new() -> Self {
        Self::default()
    }

    fn view(&mut self, bytes: &[u8], target: u32) -> usize {
        while !self.buffer.len().is_multiple_of(4) {
            self.buffer.push(0);
        }
        let offset = self.buffer.len();
        self.buffer.extend_from_slice(bytes);
        self.buffer_views.push(json!({
            "buffer": 0, "byteOffset": offset, "byteLength": bytes.len(), "target": target
        }));
        self.buffer_views.len() - 1
    }

    fn positions(&mut self, points: &[[f32; 3]]) -> usize {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        let mut bytes = Vec::with_capacity(points.len() * 12);
        for p in points {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
                bytes.extend_from_slice(&p[k].to_le_bytes());
            }
        }
        let view = self.view(&bytes, ARRAY_BUFFER);
        self.accessors.push(json!({
            "bufferView": view, "componentType": FLOAT, "count": points.len(), "type": "VEC3",
            "min": lo, "max": hi
        }));
        self.accessors.len() - 1
    }

    fn indices(&mut self, triangles: &[[u32; 3]]) -> usize {
        let bytes: Vec<u8> = triangles.iter().flatten().flat_map(|i| i.to_le_bytes()).collect();
        let view = self.view(&bytes, ELEMENT_ARRAY_BUFFER);
        self.accessors.push(json!({
            "bufferView": view, "componentType": UNSIGNED_INT, "count": triangles.len() * 3,
            "type": "SCALAR"
        }));
        self.accessors.len() - 1
    }

    fn material(&mut self, name: &str, colour: [u8; 3]) -> usize {
        let c = colour.map(|v| f32::from(v) / 255.0);
        self.materials.push(json!({
            "name": name,
            "doubleSided": true,
            "pbrMetallicRoughness": {
                "baseColorFactor": [c[0], c[1], c[2], 1.0], "metallicFactor": 0.0,
                "roughnessFactor": 0.8
            }
        }));
        self.materials.len() - 1
    }

    fn node(&mut self, name: &str, primitive: Value) {
        self.meshes.push(json!({ "name": name, "primitives": [primitive] }));
        self.nodes.push(json!({ "name": name, "mesh": self.meshes.len() - 1 }));
    }

    /// Adds a triangle mesh (skipped when it has no triangles or non-finite vertices).
    pub fn add_mesh(&mut self, name: &str, mesh: &TriMesh, colour: [u8; 3]) {
        let n = mesh.vertices.len() as u64;
        let usable = !mesh.triangles.is_empty()
            && mesh.vertices.iter().flatten().all(|c| c.is_finite())
            && mesh.triangles.iter().flatten().all(|&i| u64::from(i) < n);
        if !usable {
            return;
        }
        let position = self.positions(&mesh.vertices);
        let normal = {
            let normals = mesh.vertex_normals();
            let bytes: Vec<u8> = normals.iter().flatten().flat_map(|c| c.to_le_bytes()).collect();
            let view = self.view(&bytes, ARRAY_BUFFER);
            self.accessors.push(json!({
                "bufferView": view, "componentType": FLOAT, "count": normals.len(), "type": "VEC3"
            }));
            self.accessors.len() - 1
        };
        let indices = self.indices(&mesh.triangles);
        let material = self.material(name, colour);
        self.node(
            name,
            json!({
                "attributes": { "POSITION": position, "NORMAL": normal },
                "indices": indices, "material": material, "mode": MODE_TRIANGLES
            }),
        );
    }

    /// Adds a point cloud (non-finite points are dropped; skipped when empty).
    pub fn add_points(&mut self, name: &str, points: &[[f32; 3]], colour: [u8; 3]) {
        let finite: Vec<[f32; 3]> =
            points.iter().copied().filter(|p| p.iter().all(|c| c.is_finite())).collect();
        if finite.is_empty() {
            return;
        }
        let position = self.positions(&finite);
        let material = self.material(name, colour);
        self.node(
            name,
            json!({ "attributes": { "POSITION": position }, "material": material, "mode": MODE_POINTS }),
        );
    }

    /// Adds a gripper at `pose` (its palm and two fingers opened to the pose's width).
    pub fn add_gripper(
        &mut self,
        name: &str,
        gripper: &GripperGeometry,
        pose: &GraspPose,
        colour: [u8; 3],
    ) {
        let mut mesh = TriMesh::default();
        for corners in gripper_boxes(gripper, pose) {
            let base = mesh.vertices.len() as u32;
            mesh.vertices.extend_from_slice(&corners);
            // Corner bits: x = 1, y = 2, z = 4; faces counter-clockwise seen from outside.
            const FACES: [[u32; 4]; 6] = [
                [0, 2, 3, 1],
                [4, 5, 7, 6],
                [0, 1, 5, 4],
                [2, 6, 7, 3],
                [0, 4, 6, 2],
                [1, 3, 7, 5],
            ];
            for f in FACES {
                mesh.triangles.push([base + f[0], base + f[1], base + f[2]]);
                mesh.triangles.push([base + f[0], base + f[2], base + f[3]]);
            }
        }
        self.add_mesh(name, &mesh, colour);
    }

    /// Number of nodes (one per object, cloud and gripper added).
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    /// True when nothing was added.
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// The glTF JSON document.
    pub fn to_json(&self) -> Value {
        let mut nodes = self.nodes.clone();
        let children: Vec<usize> = (0..nodes.len()).collect();
        // z-up -> y-up: -90 degrees about x.
        let h = std::f32::consts::FRAC_1_SQRT_2;
        nodes.push(json!({ "name": "z-up object frame", "rotation": [-h, 0.0, 0.0, h], "children": children }));
        let root = nodes.len() - 1;
        let mut doc = json!({
            "asset": { "version": "2.0", "generator": concat!("transgrasp ", env!("CARGO_PKG_VERSION")) },
            "scene": 0,
            "scenes": [{ "name": "transgrasp", "nodes": [root] }],
            "nodes": nodes,
        });
        if !self.meshes.is_empty() {
            doc["meshes"] = Value::from(self.meshes.clone());
            doc["materials"] = Value::from(self.materials.clone());
            doc["accessors"] = Value::from(self.accessors.clone());
            doc["bufferViews"] = Value::from(self.buffer_views.clone());
            doc["buffers"] = json!([{
                "byteLength": self.buffer.len(),
                "uri": format!("data:application/octet-stream;base64,{}", base64(&self.buffer))
            }]);
        }
        doc
    }

    /// Writes the scene as a `.gltf` file.
    pub fn write(&self, path: &Path) -> Result<(), GltfWriteError> {
        let mut text = serde_json::to_string(&self.to_json())
            .map_err(|e| GltfWriteError { path: path.display().to_string(), source: e.into() })?;
        text.push('\n');
        std::fs::write(path, text)
            .map_err(|source| GltfWriteError { path: path.display().to_string(), source })
    }
}

/// Standard base64 (RFC 4648) with padding.
pub fn base64(bytes: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [chunk[0], *chunk.get(1).unwrap_or(&0), *chunk.get(2).unwrap_or(&0)];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for k in 0..4 {
            if k <= chunk.len() {
                out.push(ALPHABET[((n >> (18 - 6 * k)) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use transgrasp_onboard::grasp::Mat3;
    use transgrasp_onboard::sdf::Vec3;

    fn decode(s: &str) -> Vec<u8> {
        let val = |c: u8| match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            _ => 63,
        };
        let mut out = Vec::new();
        for chunk in s.as_bytes().chunks(4) {
            let pad = chunk.iter().filter(|&&c| c == b'=').count();
            let n = chunk
                .iter()
                .fold(0u32, |n, &c| (n << 6) | u32::from(if c == b'=' { 0 } else { val(c) }));
            let bytes = [(n >> 16) as u8, (n >> 8) as u8, n as u8];
            out.extend_from_slice(&bytes[..3 - pad]);
        }
        out
    }

    #[test]
    fn base64_matches_rfc4648_vectors() {
        for (plain, coded) in
            [("", ""), ("f", "Zg=="), ("fo", "Zm8="), ("foo", "Zm9v"), ("foobar", "Zm9vYmFy")]
        {
            assert_eq!(base64(plain.as_bytes()), coded);
            assert_eq!(decode(coded), plain.as_bytes());
        }
    }

    #[test]
    fn the_scene_holds_what_was_added_and_its_buffer_decodes() {
        let mut s = GltfScene::new();
        let cube = TriMesh::cuboid([0.0; 3], [0.05; 3]);
        s.add_mesh("object", &cube, [200, 200, 200]);
        s.add_points(
            "cloud",
            &[[0.0, 0.0, 0.05], [f32::NAN, 0.0, 0.0], [0.01, 0.0, 0.05]],
            [0, 0, 255],
        );
        let pose = GraspPose {
            rotation: Mat3::identity(),
            translation: Vec3::new(0.0, 0.0, -0.15),
            width: 0.1,
        };
        s.add_gripper("grasp 1", &GripperGeometry::FRANKA, &pose, [0, 255, 0]);
        s.add_points("empty", &[], [0, 0, 0]);
        assert_eq!(s.len(), 3);
        let doc = s.to_json();
        assert_eq!(doc["asset"]["version"], "2.0");
        assert_eq!(doc["nodes"].as_array().unwrap().len(), 4);
        let uri = doc["buffers"][0]["uri"].as_str().unwrap();
        let data = decode(uri.strip_prefix("data:application/octet-stream;base64,").unwrap());
        assert_eq!(data.len() as u64, doc["buffers"][0]["byteLength"].as_u64().unwrap());
        // The cloud kept its two finite points, and its first one reads back.
        let cloud = &doc["meshes"][1]["primitives"][0];
        assert_eq!(cloud["mode"], 0);
        let acc = &doc["accessors"][cloud["attributes"]["POSITION"].as_u64().unwrap() as usize];
        assert_eq!(acc["count"], 2);
        let view = &doc["bufferViews"][acc["bufferView"].as_u64().unwrap() as usize];
        let off = view["byteOffset"].as_u64().unwrap() as usize;
        let z = f32::from_le_bytes(data[off + 8..off + 12].try_into().unwrap());
        assert_eq!(z, 0.05);
        // The gripper is three boxes: 24 vertices, 36 triangles.
        let grip = &doc["meshes"][2]["primitives"][0];
        let idx = &doc["accessors"][grip["indices"].as_u64().unwrap() as usize];
        assert_eq!(idx["count"], 108);
        // Every buffer view lies inside the buffer and is 4-byte aligned.
        for v in doc["bufferViews"].as_array().unwrap() {
            let (o, l) = (v["byteOffset"].as_u64().unwrap(), v["byteLength"].as_u64().unwrap());
            assert!(o % 4 == 0 && o + l <= data.len() as u64);
        }
    }
}

//! The reconstruction as a solid, which the selection's gravity moment uses: on each category's
//! labelled source, at the source's own fitted code and size, the transfer stage's volume and
//! centre of mass match the source mesh's own.

use std::path::PathBuf;

use transgrasp::mesh::load_mesh;
use transgrasp::shapes::Category;
use transgrasp::transfer::pipeline::CategoryAssets;
use transgrasp_protocol::gripper::GripperGeometry;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Volume and centroid of a closed mesh by the divergence theorem (tetrahedra from the origin).
fn mesh_solid(vertices: &[[f32; 3]], triangles: &[[u32; 3]]) -> (f64, [f64; 3]) {
    let (mut volume, mut moment) = (0.0f64, [0.0f64; 3]);
    for t in triangles {
        let [a, b, c] = t.map(|i| vertices[i as usize].map(f64::from));
        let v = (a[0] * (b[1] * c[2] - b[2] * c[1])
            + a[1] * (b[2] * c[0] - b[0] * c[2])
            + a[2] * (b[0] * c[1] - b[1] * c[0]))
            / 6.0;
        volume += v;
        for (k, m) in moment.iter_mut().enumerate() {
            *m += v * (a[k] + b[k] + c[k]) / 4.0;
        }
    }
    (volume, moment.map(|m| m / volume))
}

#[test]
fn the_transfer_stage_weighs_the_source_as_its_mesh_does() {
    for category in [Category::Mug, Category::Bottle, Category::Bowl] {
        let name = category.name();
        let assets = CategoryAssets::load(
            category,
            &root().join("assets/models"),
            &root().join("assets/labels/jaco2-2f"),
            &root().join("assets/onboard"),
            GripperGeometry::JACO2_2F,
        )
        .unwrap_or_else(|e| panic!("{name}: {e}"));
        let stage = assets
            .transfer(&[0], &assets.source_code, assets.source_size, 40)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let solid = stage.solid.unwrap_or_else(|| panic!("{name}: no solid"));
        let mesh = load_mesh(root().join(format!("assets/labels/{name}-source.obj"))).unwrap();
        let (volume, centre) = mesh_solid(&mesh.vertices, &mesh.triangles);
        // The model's reconstruction of its own source at 40^3 (measured: mug 0.83, bottle
        // 1.01, bowl 0.84 of the mesh's volume; the walls of the mug and the bowl are about a
        // 5 mm cell thick), and its centre of mass within 2.6 mm of the mesh's.
        let ratio = f64::from(solid.volume_m3) / volume;
        assert!((0.75..1.25).contains(&ratio), "{name}: volume {ratio:.2} of the mesh's");
        let off = ((f64::from(solid.centre.x) - centre[0]).powi(2)
            + (f64::from(solid.centre.y) - centre[1]).powi(2)
            + (f64::from(solid.centre.z) - centre[2]).powi(2))
        .sqrt();
        assert!(
            off < 0.025 * f64::from(assets.source_size),
            "{name}: centre of mass {off:.4} m from the mesh's ({:?} against {centre:?})",
            solid.centre
        );
    }
}

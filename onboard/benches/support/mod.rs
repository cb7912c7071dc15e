//! Shared by the refinement bench and the `refine_profile` example: the field (a shipped
//! `.tgq` model or a synthetic one), perturbed grasps on it, and a point-counting wrapper.

#![allow(dead_code)]

use std::path::PathBuf;

use transgrasp_onboard::grasp::{GraspPoints, grasp_across};
use transgrasp_onboard::gripper_points::SplitMix64;
use transgrasp_onboard::quant::synth::{SynthShape, random_latent, random_model};
use transgrasp_onboard::quant::{Arithmetic, Decoder, Model};
use transgrasp_onboard::refine::RefinedGrasp;
use transgrasp_onboard::shapes::Scaled;
use transgrasp_onboard::{Sdf, Vec3};
use transgrasp_protocol::gripper::GripperGeometry;

/// Grasps per batch (the paper's 100 per object).
pub const GRASPS: usize = 100;
/// Contact perturbation of the generated grasps (m, at most, per point).
pub const PERTURBATION: f32 = 0.003;

/// The model the measurements run on: `$TGQ_MODEL`, else `assets/onboard/mug.tgq` when it
/// exists, else a synthetic 64-wide SIREN (latent 32). Returns the image bytes, a label and
/// whether it is synthetic.
pub fn model_bytes() -> (Vec<u8>, String, bool) {
    let path = std::env::var_os("TGQ_MODEL").map(PathBuf::from).unwrap_or_else(|| {
        PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/onboard/mug.tgq"))
    });
    match std::fs::read(&path) {
        Ok(b) => (b, path.display().to_string(), false),
        Err(_) => (
            random_model(64, &SynthShape::siren(64, 32)).expect("synthetic model"),
            "synthetic SIREN 64x3, latent 32".to_string(),
            true,
        ),
    }
}

/// Object size in metres of one shape-space unit (`$TGQ_SCALE`, default 0.15).
pub fn object_scale() -> f32 {
    std::env::var("TGQ_SCALE").ok().and_then(|s| s.parse().ok()).unwrap_or(0.15)
}

/// The dense layers' arithmetic: `$TGQ_ARITHMETIC` = `fixed` (default) or `float`.
pub fn arithmetic() -> Arithmetic {
    match std::env::var("TGQ_ARITHMETIC").as_deref() {
        Ok("float") => Arithmetic::Float,
        Ok("fixed") | Err(_) => Arithmetic::FixedPointValues,
        Ok(other) => panic!("TGQ_ARITHMETIC={other}: expected fixed or float"),
    }
}

/// The decoder of a model with a zero latent code (the category's mean shape for codes
/// regularised towards zero; a synthetic model gets a random code), in [`arithmetic`]
/// (the kernels' layout: `TRANSGRASP_LAYOUT`, the decoder's own switch).
pub fn decoder<'a>(model: Model<'a>, synthetic: bool) -> Decoder<'a> {
    let l = model.latent_dim();
    let z = if synthetic { random_latent(7, l) } else { vec![0.0; l] };
    let mut decoder = Decoder::new(model, &z).expect("latent");
    decoder.set_arithmetic(arithmetic());
    decoder
}

fn unit(rng: &mut SplitMix64) -> Vec3 {
    loop {
        let v = Vec3::new(rng.next_f32() - 0.5, rng.next_f32() - 0.5, rng.next_f32() - 0.5);
        if v.norm() > 0.1 && v.norm() <= 0.5 {
            return v.normalize();
        }
    }
}

/// `GRASPS` grasps on `sdf` (metres, object within `reach` of the origin): chords through a
/// point jittered by 1 cm about the centre along random closing axes, random approaches
/// perpendicular to them, the closing line at the finger middle, then both contacts moved by
/// up to [`PERTURBATION`] in random directions (perturbed labels). Deterministic in `seed`.
pub fn perturbed_grasps<S: Sdf>(sdf: &S, reach: f32, seed: u64) -> Vec<GraspPoints> {
    let gripper = GripperGeometry::FRANKA;
    let depth = 0.5 * (gripper.finger_base_z + gripper.finger_tip_z);
    let mut rng = SplitMix64::new(seed);
    let mut out = Vec::with_capacity(GRASPS);
    let mut tries = 0;
    while out.len() < GRASPS && tries < 100 * GRASPS {
        tries += 1;
        let y = unit(&mut rng);
        let a = unit(&mut rng);
        let v = a - y * a.dot(&y);
        if v.norm() < 0.1 {
            continue;
        }
        let center = unit(&mut rng) * (0.01 * rng.next_f32());
        let Ok(mut g) = grasp_across(sdf, &center, &y, &v.normalize(), depth, reach) else {
            continue;
        };
        if g.width() > gripper.stroke {
            continue;
        }
        g.p1 += unit(&mut rng) * (PERTURBATION * rng.next_f32());
        g.p2 += unit(&mut rng) * (PERTURBATION * rng.next_f32());
        out.push(g);
    }
    out
}

/// The field of the measurements in metres and its perturbed grasps.
pub fn field_and_grasps(
    model: Model<'_>,
    synthetic: bool,
) -> (Scaled<Decoder<'_>>, Vec<GraspPoints>) {
    let scale = object_scale();
    let field = Scaled { inner: decoder(model, synthetic), scale };
    let grasps = perturbed_grasps(&field, 0.5 * scale * 1.8, 11);
    (field, grasps)
}

/// A refinement workload of the pipeline (`host/examples/refine_fixture.rs` writes them into
/// `onboard/benches/data/transferred-<category>.txt`): an object's estimated code and size and
/// the grasps the transfer put on it.
///
/// The text format, one record a line, `#` lines ignored: `category NAME`, `gripper NAME`
/// (`jaco2-2f`: [`GripperGeometry::JACO2_2F`]), `size METRES`, `latent N z_1 .. z_N`, `grasps
/// M`, then M lines of `p1 (3) p2 (3) depth approach (3)`.
pub struct Fixture {
    pub category: String,
    pub size: f32,
    pub latent: Vec<f32>,
    pub grasps: Vec<GraspPoints>,
}

impl Fixture {
    /// The fixture of `category` (mug, bottle, bowl) in `onboard/benches/data`.
    pub fn load(category: &str) -> Result<Fixture, String> {
        let path = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../onboard/benches/data"))
            .join(format!("transferred-{category}.txt"));
        let text = std::fs::read_to_string(&path).map_err(|e| {
            format!("{}: {e} (write it with the host's refine_fixture example)", path.display())
        })?;
        Fixture::parse(&text).map_err(|e| format!("{}: {e}", path.display()))
    }

    /// Parses the text format above.
    pub fn parse(text: &str) -> Result<Fixture, String> {
        let num = |s: &str| s.parse::<f32>().map_err(|e| format!("`{s}`: {e}"));
        let mut fixture = Fixture {
            category: String::new(),
            size: f32::NAN,
            latent: Vec::new(),
            grasps: Vec::new(),
        };
        let mut expected = None;
        for line in text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')) {
            let words: Vec<&str> = line.split_whitespace().collect();
            match words.as_slice() {
                ["category", name] => fixture.category = (*name).to_string(),
                ["gripper", "jaco2-2f"] => {}
                ["gripper", other] => {
                    return Err(format!("gripper `{other}`: only jaco2-2f is known here"));
                }
                ["size", s] => fixture.size = num(s)?,
                ["latent", n, zs @ ..] => {
                    fixture.latent = zs.iter().map(|s| num(s)).collect::<Result<_, _>>()?;
                    if n.parse::<usize>().ok() != Some(fixture.latent.len()) {
                        return Err(format!(
                            "latent: {n} announced, {} given",
                            fixture.latent.len()
                        ));
                    }
                }
                ["grasps", m] => {
                    expected = Some(m.parse::<usize>().map_err(|e| format!("grasps `{m}`: {e}"))?)
                }
                row if row.len() == 10 => {
                    let v: Vec<f32> = row.iter().map(|s| num(s)).collect::<Result<_, _>>()?;
                    fixture.grasps.push(GraspPoints {
                        p1: Vec3::new(v[0], v[1], v[2]),
                        p2: Vec3::new(v[3], v[4], v[5]),
                        depth: v[6],
                        approach: Vec3::new(v[7], v[8], v[9]),
                    });
                }
                _ => return Err(format!("unexpected line `{line}`")),
            }
        }
        if expected != Some(fixture.grasps.len())
            || fixture.size.is_nan()
            || fixture.size <= 0.0
            || fixture.latent.is_empty()
        {
            return Err(format!(
                "incomplete: {} grasps (announced {expected:?}), size {}, latent of {}",
                fixture.grasps.len(),
                fixture.size,
                fixture.latent.len()
            ));
        }
        Ok(fixture)
    }

    /// The text format above, `header` as its first (`#`) line; each float in the shortest
    /// form that reads back to the same `f32`.
    pub fn to_text(&self, header: &str) -> String {
        let words = |v: &[f32]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(" ");
        let mut text = format!(
            "# transgrasp refinement fixture 1: {header}\ncategory {}\ngripper jaco2-2f\nsize {}\nlatent {} {}\ngrasps {}\n",
            self.category,
            self.size,
            self.latent.len(),
            words(&self.latent),
            self.grasps.len()
        );
        for q in &self.grasps {
            let (p1, p2, v) = (q.p1, q.p2, q.approach);
            text += &words(&[p1.x, p1.y, p1.z, p2.x, p2.y, p2.z, q.depth, v.x, v.y, v.z]);
            text.push('\n');
        }
        text
    }

    /// The quantized decoder of `model` at this fixture's code, in metres.
    pub fn field<'a>(&self, model: Model<'a>) -> Result<Scaled<Decoder<'a>>, String> {
        let mut decoder = Decoder::new(model, &self.latent).map_err(|e| format!("{e:?}"))?;
        decoder.set_arithmetic(arithmetic());
        Ok(Scaled { inner: decoder, scale: self.size })
    }
}

/// The shipped `.tgq` of `category`.
pub fn category_model_bytes(category: &str) -> Result<Vec<u8>, String> {
    let path = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/onboard"))
        .join(format!("{category}.tgq"));
    std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))
}

/// A digest of refined grasps, to check that a change of cost left the refinement alone (and
/// that two callers refined the same input alike): the summed total loss, kept steps and
/// contact coordinates of the valid ones.
pub fn digest(refined: &[RefinedGrasp]) -> String {
    let (mut loss, mut kept, mut contacts) = (0.0f64, 0u64, 0.0f64);
    for r in refined.iter().filter(|r| r.is_valid()) {
        loss += f64::from(r.loss.total);
        kept += u64::from(r.best_step);
        contacts += f64::from(r.grasp.p1.sum() + r.grasp.p2.sum());
    }
    format!("total loss {loss:.6}, kept steps {kept}, contact sum {contacts:.6}")
}

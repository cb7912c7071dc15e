//! Model files: `<dir>/<category>.safetensors` (all f32) and `<dir>/<category>.json`.
//!
//! The shared convention (read by the onboard-quantization code): tensors `template.{i}.weight`
//! `[out, in]`, `template.{i}.bias` `[out]`, likewise `deform.{i}.*` (Deform-Net layer 0 input
//! columns `[x0, x1, x2, z0..z_{L-1}]`), hidden layers apply the config's activation with SIREN's
//! w0 already folded into W and b, the last layer of each net is linear. Optional: `latents`
//! `[n_shapes, L]` (the fitted training codes) and the Shape Encoder as `encoder.point.{i}.*`,
//! `encoder.head.{i}.*` (ReLU, last head layer linear). Networks see shape space only.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use super::decoder::{DifWeights, FloatLayer, FloatMlp};
use super::deform_net::DeformNetConfig;
use super::encoder::{EncoderConfig, EncoderWeights};
use super::template_net::TemplateNetConfig;
use super::train::{TrainConfig, TrainReport};
use super::{NnError, Result};

/// The model JSON: the network config (shared convention) plus the training record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Latent code size L.
    pub latent_dim: usize,
    /// Template-Net.
    pub template: TemplateNetConfig,
    /// Deform-Net.
    pub deform: DeformNetConfig,
    /// Shape Encoder, when trained.
    #[serde(default)]
    pub encoder: Option<EncoderConfig>,
    /// Category name.
    #[serde(default)]
    pub category: String,
    /// Training hyper-parameters.
    #[serde(default)]
    pub train: Option<TrainConfig>,
    /// Training report (loss curves, times, the command).
    #[serde(default)]
    pub report: Option<TrainReport>,
}

/// A complete category model in float form.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapeModel {
    /// The JSON side.
    pub config: ModelConfig,
    /// The DIF-Decoder.
    pub dif: DifWeights,
    /// Fitted training codes, `n_shapes` rows of L.
    pub latents: Vec<Vec<f32>>,
    /// The Shape Encoder.
    pub encoder: Option<EncoderWeights>,
}

/// Paths of the two files of `category` in `dir`.
pub fn model_paths(dir: &Path, category: &str) -> (PathBuf, PathBuf) {
    (dir.join(format!("{category}.safetensors")), dir.join(format!("{category}.json")))
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn push_layers(out: &mut Vec<(String, Vec<usize>, Vec<u8>)>, prefix: &str, layers: &[FloatLayer]) {
    for (i, l) in layers.iter().enumerate() {
        out.push((format!("{prefix}.{i}.weight"), vec![l.n_out, l.n_in], f32_bytes(&l.weight)));
        out.push((format!("{prefix}.{i}.bias"), vec![l.n_out], f32_bytes(&l.bias)));
    }
}

impl ShapeModel {
    /// The first `n` held-out test objects of the dataset this model was trained on (the
    /// training-set size of its report and the seed of its training config; each another base
    /// shape, [`crate::shapes::dataset::test_objects`]): the objects `transgrasp eval`
    /// evaluates on.
    pub fn test_shapes(
        &self,
        category: crate::shapes::Category,
        n: usize,
    ) -> Vec<crate::shapes::dataset::PlannedShape> {
        let n_train = self.config.report.as_ref().map_or(0, |r| r.n_shapes);
        let seed = self.config.train.as_ref().map_or(0, |t| t.seed);
        crate::shapes::dataset::test_objects(&super::data::spec(category, n_train, n, seed), n)
    }

    /// The mean of the fitted training codes (zeros without any): the category's "average
    /// shape", where searches start.
    pub fn mean_code(&self) -> Vec<f32> {
        let l = self.dif.latent_dim;
        let mut mean = vec![0.0f32; l];
        for z in &self.latents {
            for (m, v) in mean.iter_mut().zip(z) {
                *m += v / self.latents.len() as f32;
            }
        }
        mean
    }

    /// Writes `<dir>/<category>.safetensors` and `<dir>/<category>.json`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let (st_path, json_path) = model_paths(dir, &self.config.category);
        std::fs::create_dir_all(dir)
            .map_err(|source| NnError::Io { path: dir.to_path_buf(), source })?;
        let mut tensors = Vec::new();
        push_layers(&mut tensors, "template", &self.dif.template.layers);
        push_layers(&mut tensors, "deform", &self.dif.deform.layers);
        push_layers(&mut tensors, "deform.cond", &self.dif.deform_cond);
        if let Some(c) = &self.dif.level {
            push_layers(&mut tensors, "deform.level", std::slice::from_ref(c));
        }
        if !self.latents.is_empty() {
            let flat: Vec<f32> = self.latents.iter().flatten().copied().collect();
            tensors.push((
                "latents".into(),
                vec![self.latents.len(), self.dif.latent_dim],
                f32_bytes(&flat),
            ));
        }
        if let Some(enc) = &self.encoder {
            push_layers(&mut tensors, "encoder.point", &enc.point);
            push_layers(&mut tensors, "encoder.head", &enc.head);
        }
        let weights_err = |message: String| NnError::Weights { path: st_path.clone(), message };
        let views = tensors
            .iter()
            .map(|(name, shape, bytes)| {
                TensorView::new(Dtype::F32, shape.clone(), bytes)
                    .map(|v| (name.clone(), v))
                    .map_err(|e| weights_err(e.to_string()))
            })
            .collect::<Result<Vec<_>>>()?;
        let meta = HashMap::from([("format".to_string(), "transgrasp-dif-v1".to_string())]);
        let bytes =
            safetensors::serialize(views, Some(meta)).map_err(|e| weights_err(e.to_string()))?;
        std::fs::write(&st_path, bytes)
            .map_err(|source| NnError::Io { path: st_path.clone(), source })?;
        let json = serde_json::to_string_pretty(&self.config)
            .map_err(|source| NnError::Config { path: json_path.clone(), source })?;
        std::fs::write(&json_path, json + "\n")
            .map_err(|source| NnError::Io { path: json_path.clone(), source })?;
        Ok(())
    }

    /// Reads the model of `category` from `dir`.
    pub fn load(dir: &Path, category: &str) -> Result<Self> {
        let (st_path, json_path) = model_paths(dir, category);
        let json = std::fs::read_to_string(&json_path)
            .map_err(|source| NnError::Io { path: json_path.clone(), source })?;
        let config: ModelConfig = serde_json::from_str(&json)
            .map_err(|source| NnError::Config { path: json_path.clone(), source })?;
        let bytes = std::fs::read(&st_path)
            .map_err(|source| NnError::Io { path: st_path.clone(), source })?;
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|e| NnError::Weights { path: st_path.clone(), message: e.to_string() })?;
        let reader = Reader { st: &st, path: &st_path };
        let l = config.latent_dim;
        let template = FloatMlp {
            layers: reader.layers("template", &config.template.mlp.layer_sizes(3, 1))?,
            activation: config.template.mlp.activation(),
        };
        let deform = FloatMlp {
            layers: reader.layers("deform", &config.deform.mlp.layer_sizes(3 + l, 3))?,
            activation: config.deform.mlp.activation(),
        };
        let deform_cond = if config.deform.condition_all {
            let sizes: Vec<(usize, usize)> =
                config.deform.mlp.layer_sizes(3 + l, 3)[1..].iter().map(|&(_, o)| (l, o)).collect();
            reader.layers("deform.cond", &sizes)?
        } else {
            Vec::new()
        };
        let level = if config.deform.level {
            reader.layers("deform.level", &[(l, 1)])?.pop()
        } else {
            None
        };
        let latents = if st.names().contains(&"latents") {
            let (shape, flat) = reader.tensor("latents")?;
            if shape.len() != 2 || shape[1] != l {
                return Err(NnError::Shape {
                    name: "latents".into(),
                    got: shape,
                    expected: vec![0, l],
                });
            }
            flat.chunks(l).map(<[f32]>::to_vec).collect()
        } else {
            Vec::new()
        };
        let encoder = match &config.encoder {
            Some(ec) => {
                let mut sizes = Vec::new();
                let mut prev = 3;
                for &w in &ec.point {
                    sizes.push((prev, w));
                    prev = w;
                }
                let point = reader.layers("encoder.point", &sizes)?;
                let mut sizes = Vec::new();
                for &w in ec.head.iter().chain(std::iter::once(&l)) {
                    sizes.push((prev, w));
                    prev = w;
                }
                let head = reader.layers("encoder.head", &sizes)?;
                Some(EncoderWeights { point, head, n_points: ec.n_points })
            }
            None => None,
        };
        Ok(Self {
            dif: DifWeights { latent_dim: l, template, deform, deform_cond, level },
            latents,
            encoder,
            config,
        })
    }
}

struct Reader<'a, 'd> {
    st: &'a SafeTensors<'d>,
    path: &'a Path,
}

impl Reader<'_, '_> {
    fn tensor(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>)> {
        let t = self.st.tensor(name).map_err(|e| NnError::Weights {
            path: self.path.to_path_buf(),
            message: format!("tensor {name}: {e}"),
        })?;
        if t.dtype() != Dtype::F32 {
            return Err(NnError::Weights {
                path: self.path.to_path_buf(),
                message: format!("tensor {name} is {:?}, expected F32", t.dtype()),
            });
        }
        let data = t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        Ok((t.shape().to_vec(), data))
    }

    fn layers(&self, prefix: &str, sizes: &[(usize, usize)]) -> Result<Vec<FloatLayer>> {
        sizes
            .iter()
            .enumerate()
            .map(|(i, &(n_in, n_out))| {
                let wname = format!("{prefix}.{i}.weight");
                let (ws, weight) = self.tensor(&wname)?;
                if ws != [n_out, n_in] {
                    return Err(NnError::Shape {
                        name: wname,
                        got: ws,
                        expected: vec![n_out, n_in],
                    });
                }
                let bname = format!("{prefix}.{i}.bias");
                let (bs, bias) = self.tensor(&bname)?;
                if bs != [n_out] {
                    return Err(NnError::Shape { name: bname, got: bs, expected: vec![n_out] });
                }
                Ok(FloatLayer { weight, bias, n_in, n_out })
            })
            .collect()
    }
}

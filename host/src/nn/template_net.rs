//! Template-Net T: R^3 -> R (paper eq. 1): the category's template SDF, shared by every instance.
//!
//! REFERENCE: a SIREN 3 -> 128 x 4 -> 1 (about 50k parameters). Here 3 -> 32 x 3 -> 1 by default
//! (2.3k parameters, see the module docs of [`crate::nn`] for why).

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::MlpConfig;
use super::tangent::Mlp;

/// Configuration of a Template-Net (the `template` object of the model JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TemplateNetConfig {
    /// Hidden widths and activation.
    #[serde(flatten)]
    pub mlp: MlpConfig,
}

impl Default for TemplateNetConfig {
    fn default() -> Self {
        Self { mlp: MlpConfig::siren(32, 3) }
    }
}

/// Template-Net.
#[derive(Module, Debug)]
pub struct TemplateNet {
    /// The MLP 3 -> hidden -> 1.
    pub mlp: Mlp,
}

impl TemplateNet {
    /// A freshly initialised Template-Net.
    pub fn new(cfg: &TemplateNetConfig, rng: &mut ChaCha8Rng, device: &Device) -> Self {
        Self { mlp: Mlp::init(&cfg.mlp, 3, 1, 1.0, rng, device) }
    }

    /// Template SDF at template-space points `y` (`[N, 3]` -> `[N, 1]`).
    pub fn forward(&self, y: Tensor<2>) -> Tensor<2> {
        self.mlp.forward(y)
    }

    /// Template SDF and its exact gradient (`[N, 1]`, `[N, 3]`), by forward-mode tangents.
    pub fn forward_with_gradient(&self, y: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let [n, _] = y.dims();
        let (sdf, t) = self.mlp.forward_with_tangents(y, 3);
        (sdf, t.reshape([3, n]).transpose())
    }
}

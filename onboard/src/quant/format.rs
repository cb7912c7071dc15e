//! The `.tgq` quantized model format: zero-copy parsing ([`Model::parse`]) and writing
//! ([`emit`]). The byte layout is specified in `onboard/FORMAT.md`; this file is its reference
//! implementation.
//!
//! Panic contract: nothing here panics on any input. [`Model::parse`] reads only inside the
//! slice it is given, checks every length before it reads, and returns a [`FormatError`] for
//! anything it cannot vouch for. [`emit`] writes only inside its output buffer.

use core::fmt;

/// Magic bytes at offset 0.
pub const MAGIC: [u8; 4] = *b"TGQM";
/// The format version this crate reads and writes.
pub const VERSION: u16 = 1;
/// Widest hidden layer (neurons) a model may have: bounds the decoder's stack buffers.
pub const MAX_WIDTH: usize = 128;
/// Largest latent code.
pub const MAX_LATENT: usize = 256;
/// Most layers (hidden + output) per network.
pub const MAX_LAYERS: usize = 8;
/// Every array in the file starts at a multiple of this many bytes from the file start, and
/// every int8 weight row is padded to a multiple of it.
pub const ALIGN: usize = 16;
/// Input width of the Template-Net (a point).
pub const POINT_DIM: usize = 3;
/// Output width of the Template-Net (the SDF).
pub const TEMPLATE_OUT: usize = 1;
/// Output width of the Deform-Net (the offset).
pub const DEFORM_OUT: usize = 3;
/// Size of the fixed part of the header (before the layer widths).
pub const FIXED_HEADER_LEN: usize = 24;
/// Size of the CRC trailer.
pub const CRC_LEN: usize = 4;
/// Which network of the decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NetKind {
    /// Template-Net T: point -> SDF.
    Template,
    /// Deform-Net D: (latent, point) -> offset.
    Deform,
}

impl fmt::Display for NetKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            NetKind::Template => "template",
            NetKind::Deform => "deform",
        })
    }
}

/// The hidden-layer activation of a network (its last layer is linear).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Activation {
    /// sin(h), with SIREN's w0 already folded into the weights and biases.
    Sine,
    /// max(0, h).
    Relu,
    /// log(1 + exp(beta h)) / beta.
    Softplus {
        /// Sharpness (finite, > 0).
        beta: f32,
    },
}

impl Activation {
    /// The byte code of the activation in the header.
    pub fn code(self) -> u8 {
        match self {
            Activation::Sine => 0,
            Activation::Relu => 1,
            Activation::Softplus { .. } => 2,
        }
    }

    fn beta(self) -> f32 {
        match self {
            Activation::Softplus { beta } => beta,
            _ => 0.0,
        }
    }

    fn from_code(code: u8, beta: f32, net: NetKind) -> Result<Self, FormatError> {
        match code {
            0 => Ok(Activation::Sine),
            1 => Ok(Activation::Relu),
            2 if beta.is_finite() && beta > 0.0 => Ok(Activation::Softplus { beta }),
            2 => Err(FormatError::BadBeta { net }),
            other => Err(FormatError::UnknownActivation { net, code: other }),
        }
    }
}

/// Why a `.tgq` image was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum FormatError {
    /// The image is shorter than its header says (or than a header).
    Truncated {
        /// Bytes needed.
        needed: usize,
        /// Bytes available.
        got: usize,
    },
    /// The first four bytes are not [`MAGIC`]: not a `.tgq` file.
    BadMagic,
    /// A version this build cannot read.
    UnsupportedVersion(u16),
    /// The latent code is larger than [`MAX_LATENT`].
    LatentTooLarge(usize),
    /// A network has no layers or more than [`MAX_LAYERS`].
    BadLayerCount {
        /// Which network.
        net: NetKind,
        /// Layers in the header.
        layers: usize,
    },
    /// A hidden width is zero or above [`MAX_WIDTH`].
    BadWidth {
        /// Which network.
        net: NetKind,
        /// Index into the network's widths (0 = input).
        index: usize,
        /// The width.
        width: usize,
    },
    /// The input or output width of a network is not what the decoder needs (template 3 -> 1,
    /// deform 3 + latent -> 3).
    BadInterface {
        /// Which network.
        net: NetKind,
    },
    /// An activation code this version does not know.
    UnknownActivation {
        /// Which network.
        net: NetKind,
        /// The code.
        code: u8,
    },
    /// Softplus with a non-finite or non-positive beta.
    BadBeta {
        /// Which network.
        net: NetKind,
    },
    /// The length field disagrees with the length the shapes imply.
    LengthMismatch {
        /// From the header.
        stored: usize,
        /// From the shapes.
        expected: usize,
    },
    /// The CRC-32 trailer does not match the contents: the image is corrupt.
    BadCrc {
        /// In the file.
        stored: u32,
        /// Over the bytes.
        computed: u32,
    },
    /// A scale, bias or float weight is NaN or infinite.
    NonFinite {
        /// Which network.
        net: NetKind,
        /// Layer index.
        layer: usize,
    },
}

impl fmt::Display for FormatError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            FormatError::Truncated { needed, got } => {
                write!(f, "truncated model image: {got} bytes, {needed} needed")
            }
            FormatError::BadMagic => f.write_str("not a .tgq model (bad magic)"),
            FormatError::UnsupportedVersion(v) => {
                write!(f, ".tgq version {v} unsupported (this build reads {VERSION}); re-export")
            }
            FormatError::LatentTooLarge(l) => {
                write!(f, "latent size {l} over the onboard capacity {MAX_LATENT}")
            }
            FormatError::BadLayerCount { net, layers } => {
                write!(f, "{net} net has {layers} layers (1..={MAX_LAYERS} supported)")
            }
            FormatError::BadWidth { net, index, width } => {
                write!(f, "{net} net width {index} is {width} (1..={MAX_WIDTH} supported)")
            }
            FormatError::BadInterface { net } => {
                write!(f, "{net} net has the wrong input or output width")
            }
            FormatError::UnknownActivation { net, code } => {
                write!(f, "{net} net: unknown activation code {code}")
            }
            FormatError::BadBeta { net } => write!(f, "{net} net: softplus beta must be > 0"),
            FormatError::LengthMismatch { stored, expected } => {
                write!(f, "model length field {stored} but the shapes need {expected}")
            }
            FormatError::BadCrc { stored, computed } => {
                write!(f, "model CRC mismatch (stored {stored:#010x}, computed {computed:#010x})")
            }
            FormatError::NonFinite { net, layer } => {
                write!(f, "{net} net layer {layer}: non-finite scale, bias or weight")
            }
        }
    }
}

impl core::error::Error for FormatError {}

/// CRC-32 (ISO-HDLC, the zlib/PNG CRC: reflected polynomial 0xEDB88320, init and xorout
/// 0xFFFFFFFF) of `bytes`. `crc32(b"123456789") == 0xCBF43926`.
pub fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        let index = usize::from((crc as u8) ^ b);
        crc = CRC_TABLE.get(index).copied().unwrap_or(0) ^ (crc >> 8);
    }
    !crc
}

// Evaluated at compile time: an out-of-range index would be a build error, not a panic.
#[allow(clippy::indexing_slicing)]
const CRC_TABLE: [u32; 256] = {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            k += 1;
        }
        table[i] = c;
        i += 1;
    }
    table
};

/// Reads a little-endian f32 from a 4-byte chunk (0 for a shorter one, which callers never
/// pass: they use `chunks_exact(4)`).
#[inline(always)]
pub(crate) fn le_f32(c: &[u8]) -> f32 {
    match c {
        [a, b, c, d] => f32::from_le_bytes([*a, *b, *c, *d]),
        _ => 0.0,
    }
}

#[inline]
fn le_u16(bytes: &[u8], at: usize) -> u16 {
    match bytes.get(at..at + 2) {
        Some([a, b]) => u16::from_le_bytes([*a, *b]),
        _ => 0,
    }
}

#[inline]
fn le_u32(bytes: &[u8], at: usize) -> u32 {
    match bytes.get(at..at + 4) {
        Some([a, b, c, d]) => u32::from_le_bytes([*a, *b, *c, *d]),
        _ => 0,
    }
}

/// Bytes of an int8 row of `n` weights (padded to [`ALIGN`]).
pub const fn row_stride(n: usize) -> usize {
    n.next_multiple_of(ALIGN)
}

const fn align(n: usize) -> usize {
    n.next_multiple_of(ALIGN)
}

/// One layer of a parsed model: views into the image, no copies.
///
/// Layer 0 of a network has `point_weights` (f32 `[out][3]`) for the point coordinates; in the
/// Deform-Net it also has the latent columns as int8 rows (`weights`, `scales`), which only the
/// per-object setup reads. Later layers have int8 `weights` `[out][stride]` and per-row
/// `scales`. `bias` is f32 `[out]` in every layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LayerView<'a> {
    /// Input width (for layer 0: 3, plus the latent size in the Deform-Net).
    pub in_dim: usize,
    /// Output width.
    pub out_dim: usize,
    /// Bytes per int8 row.
    pub stride: usize,
    /// f32 `[out][3]`, layer 0 only.
    pub point_weights: &'a [u8],
    /// f32 `[out]` per-row scales of `weights` (empty for the Template-Net's layer 0).
    pub scales: &'a [u8],
    /// int8 `[out][stride]`.
    pub weights: &'a [u8],
    /// f32 `[out]`.
    pub bias: &'a [u8],
}

impl LayerView<'static> {
    const EMPTY: LayerView<'static> = LayerView {
        in_dim: 0,
        out_dim: 0,
        stride: 0,
        point_weights: &[],
        scales: &[],
        weights: &[],
        bias: &[],
    };
}

impl<'a> LayerView<'a> {
    /// The biases.
    pub fn biases(&self) -> impl Iterator<Item = f32> + 'a {
        self.bias.chunks_exact(4).map(le_f32)
    }

    /// The per-row scales of the int8 weights.
    pub fn row_scales(&self) -> impl Iterator<Item = f32> + 'a {
        self.scales.chunks_exact(4).map(le_f32)
    }

    /// The int8 weight rows (padding included: `stride` bytes each, the first `in_dim` (or
    /// latent-size, in layer 0) of which are weights).
    pub fn rows(&self) -> core::slice::ChunksExact<'a, u8> {
        self.weights.chunks_exact(self.stride.max(1))
    }

    /// The f32 point weights of layer 0, one `[w_x, w_y, w_z]` per output.
    pub fn point_rows(&self) -> impl Iterator<Item = [f32; 3]> + 'a {
        self.point_weights.chunks_exact(12).map(|c| {
            let mut w = [0.0; 3];
            for (wi, b) in w.iter_mut().zip(c.chunks_exact(4)) {
                *wi = le_f32(b);
            }
            w
        })
    }
}

/// One parsed network.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NetView<'a> {
    /// Hidden-layer activation.
    pub activation: Activation,
    layer_count: usize,
    layers: [LayerView<'a>; MAX_LAYERS],
}

impl<'a> NetView<'a> {
    /// The layers, input first.
    pub fn layers(&self) -> &[LayerView<'a>] {
        self.layers.get(..self.layer_count).unwrap_or(&[])
    }
}

/// A validated `.tgq` model: a zero-copy view of the image it was parsed from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Model<'a> {
    latent_dim: usize,
    template: NetView<'a>,
    deform: NetView<'a>,
    bytes: &'a [u8],
}

/// Shapes read from a header (before the arrays are located).
struct Header {
    latent_dim: usize,
    template_layers: usize,
    deform_layers: usize,
    template_act: Activation,
    deform_act: Activation,
    total_len: usize,
    dims_len: usize,
}

fn read_header(bytes: &[u8]) -> Result<Header, FormatError> {
    if bytes.len() < FIXED_HEADER_LEN {
        return Err(FormatError::Truncated { needed: FIXED_HEADER_LEN, got: bytes.len() });
    }
    if bytes.get(..4) != Some(&MAGIC[..]) {
        return Err(FormatError::BadMagic);
    }
    let version = le_u16(bytes, 4);
    if version != VERSION {
        return Err(FormatError::UnsupportedVersion(version));
    }
    let latent_dim = usize::from(le_u16(bytes, 6));
    if latent_dim > MAX_LATENT {
        return Err(FormatError::LatentTooLarge(latent_dim));
    }
    let byte = |at: usize| bytes.get(at).copied().unwrap_or(0);
    let template_layers = usize::from(byte(8));
    let deform_layers = usize::from(byte(10));
    for (net, layers) in [(NetKind::Template, template_layers), (NetKind::Deform, deform_layers)] {
        if layers == 0 || layers > MAX_LAYERS {
            return Err(FormatError::BadLayerCount { net, layers });
        }
    }
    let template_beta = f32::from_bits(le_u32(bytes, 12));
    let deform_beta = f32::from_bits(le_u32(bytes, 16));
    let template_act = Activation::from_code(byte(9), template_beta, NetKind::Template)?;
    let deform_act = Activation::from_code(byte(11), deform_beta, NetKind::Deform)?;
    let total_len = le_u32(bytes, 20) as usize;
    let dims_len = 2 * (template_layers + 1 + deform_layers + 1);
    Ok(Header {
        latent_dim,
        template_layers,
        deform_layers,
        template_act,
        deform_act,
        total_len,
        dims_len,
    })
}

/// Offsets of a layer's arrays, computed from its shape (the layout of FORMAT.md).
#[derive(Debug, Clone, Copy)]
struct LayerLayout {
    point_weights: (usize, usize),
    bias: (usize, usize),
    scales: (usize, usize),
    weights: (usize, usize),
    stride: usize,
    end: usize,
}

fn layer_layout(
    net: NetKind,
    index: usize,
    in_dim: usize,
    out_dim: usize,
    at: usize,
) -> LayerLayout {
    let f32s = 4 * out_dim;
    if index == 0 {
        let point_weights = (at, 3 * f32s);
        let bias = (align(at + 3 * f32s), f32s);
        let mut end = align(bias.0 + f32s);
        let (scales, weights, stride) = if net == NetKind::Deform {
            let latent = in_dim.saturating_sub(POINT_DIM);
            let stride = row_stride(latent);
            let scales = (end, f32s);
            let weights = (align(end + f32s), out_dim * stride);
            end = align(weights.0 + weights.1);
            (scales, weights, stride)
        } else {
            ((end, 0), (end, 0), 0)
        };
        LayerLayout { point_weights, bias, scales, weights, stride, end }
    } else {
        let stride = row_stride(in_dim);
        let scales = (at, f32s);
        let bias = (align(at + f32s), f32s);
        let weights = (align(bias.0 + f32s), out_dim * stride);
        let end = align(weights.0 + weights.1);
        LayerLayout { point_weights: (at, 0), bias, scales, weights, stride, end }
    }
}

fn slice(bytes: &[u8], (at, len): (usize, usize)) -> Result<&[u8], FormatError> {
    bytes.get(at..at + len).ok_or(FormatError::Truncated { needed: at + len, got: bytes.len() })
}

fn all_finite(bytes: &[u8]) -> bool {
    bytes.chunks_exact(4).all(|c| le_f32(c).is_finite())
}

/// Widths of both nets: `[template dims..., deform dims...]`, validated.
fn read_dims(
    bytes: &[u8],
    h: &Header,
) -> Result<([usize; MAX_LAYERS + 1], [usize; MAX_LAYERS + 1]), FormatError> {
    let needed = FIXED_HEADER_LEN + h.dims_len;
    if bytes.len() < needed {
        return Err(FormatError::Truncated { needed, got: bytes.len() });
    }
    let mut template = [0usize; MAX_LAYERS + 1];
    let mut deform = [0usize; MAX_LAYERS + 1];
    let mut at = FIXED_HEADER_LEN;
    for (net, dims, layers, input, output) in [
        (NetKind::Template, &mut template, h.template_layers, POINT_DIM, TEMPLATE_OUT),
        (NetKind::Deform, &mut deform, h.deform_layers, POINT_DIM + h.latent_dim, DEFORM_OUT),
    ] {
        for (index, d) in dims.iter_mut().take(layers + 1).enumerate() {
            *d = usize::from(le_u16(bytes, at));
            at += 2;
            let interface = if index == 0 {
                Some(input)
            } else if index == layers {
                Some(output)
            } else {
                None
            };
            match interface {
                Some(w) if *d != w => return Err(FormatError::BadInterface { net }),
                Some(_) => {}
                None if *d == 0 || *d > MAX_WIDTH => {
                    return Err(FormatError::BadWidth { net, index, width: *d });
                }
                None => {}
            }
        }
    }
    Ok((template, deform))
}

/// The total image length the shapes imply, and where the arrays start.
fn layout_len(h: &Header, template: &[usize], deform: &[usize]) -> usize {
    let mut at = align(FIXED_HEADER_LEN + h.dims_len);
    for (net, dims, layers) in [
        (NetKind::Template, template, h.template_layers),
        (NetKind::Deform, deform, h.deform_layers),
    ] {
        for (index, w) in dims.windows(2).take(layers).enumerate() {
            if let [i, o] = *w {
                at = layer_layout(net, index, i, o, at).end;
            }
        }
    }
    at + CRC_LEN
}

impl<'a> Model<'a> {
    /// Parses and validates a `.tgq` image. `bytes` may be longer than the image (a flash
    /// partition); the header's length field says where it ends. Checks, in order: header
    /// length, magic, version, capacities, activation codes, the length the shapes imply, the
    /// CRC-32 trailer, and that every f32 is finite. Reads nothing outside `bytes`; O(len).
    pub fn parse(bytes: &'a [u8]) -> Result<Self, FormatError> {
        let h = read_header(bytes)?;
        let (tdims, ddims) = read_dims(bytes, &h)?;
        let expected = layout_len(&h, &tdims, &ddims);
        if h.total_len != expected {
            return Err(FormatError::LengthMismatch { stored: h.total_len, expected });
        }
        if bytes.len() < expected {
            return Err(FormatError::Truncated { needed: expected, got: bytes.len() });
        }
        let body = slice(bytes, (0, expected - CRC_LEN))?;
        let stored = le_u32(bytes, expected - CRC_LEN);
        let computed = crc32(body);
        if stored != computed {
            return Err(FormatError::BadCrc { stored, computed });
        }

        let mut at = align(FIXED_HEADER_LEN + h.dims_len);
        let mut nets = [
            NetView {
                activation: h.template_act,
                layer_count: h.template_layers,
                layers: [LayerView::EMPTY; MAX_LAYERS],
            },
            NetView {
                activation: h.deform_act,
                layer_count: h.deform_layers,
                layers: [LayerView::EMPTY; MAX_LAYERS],
            },
        ];
        for ((net, dims), view) in [(NetKind::Template, &tdims), (NetKind::Deform, &ddims)]
            .into_iter()
            .zip(nets.iter_mut())
        {
            let count = view.layer_count;
            for (index, (w, layer)) in
                dims.windows(2).zip(view.layers.iter_mut()).take(count).enumerate()
            {
                let [in_dim, out_dim] = *w else { continue };
                let l = layer_layout(net, index, in_dim, out_dim, at);
                at = l.end;
                *layer = LayerView {
                    in_dim,
                    out_dim,
                    stride: l.stride,
                    point_weights: slice(body, l.point_weights)?,
                    scales: slice(body, l.scales)?,
                    weights: slice(body, l.weights)?,
                    bias: slice(body, l.bias)?,
                };
                if !(all_finite(layer.point_weights)
                    && all_finite(layer.scales)
                    && all_finite(layer.bias))
                {
                    return Err(FormatError::NonFinite { net, layer: index });
                }
            }
        }
        let [template, deform] = nets;
        Ok(Model { latent_dim: h.latent_dim, template, deform, bytes: body })
    }

    /// Size of the latent code the Deform-Net takes.
    pub fn latent_dim(&self) -> usize {
        self.latent_dim
    }

    /// The Template-Net.
    pub fn template(&self) -> &NetView<'a> {
        &self.template
    }

    /// The Deform-Net.
    pub fn deform(&self) -> &NetView<'a> {
        &self.deform
    }

    /// The image (without the CRC trailer).
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }

    /// Multiply-accumulates per point for the SDF alone (setup excluded; the latent columns of
    /// the Deform-Net's layer 0 are paid once per object). The gradient costs four times the
    /// int8 part (three tangents ride along).
    pub fn macs_per_point(&self) -> usize {
        let net_macs = |n: &NetView<'_>| {
            n.layers()
                .iter()
                .enumerate()
                .map(|(i, l)| if i == 0 { POINT_DIM * l.out_dim } else { l.in_dim * l.out_dim })
                .sum::<usize>()
        };
        net_macs(&self.template) + net_macs(&self.deform)
    }
}

/// One layer to write. Layer 0: `point_weights` f32 `[out][3]`; in the Deform-Net also
/// `weights` int8 `[out][latent]` (unpadded, row-major) with `scales` `[out]`; in the
/// Template-Net `weights` and `scales` are empty. Later layers: `weights` int8 `[out][in]`
/// (unpadded), `scales` `[out]`, `point_weights` empty. `bias` `[out]` always.
#[derive(Debug, Clone, Copy)]
pub struct LayerSpec<'a> {
    /// Input width.
    pub in_dim: usize,
    /// Output width.
    pub out_dim: usize,
    /// f32 point weights (layer 0).
    pub point_weights: &'a [f32],
    /// Per-row scales of `weights`.
    pub scales: &'a [f32],
    /// int8 weights, unpadded rows.
    pub weights: &'a [i8],
    /// Biases.
    pub bias: &'a [f32],
}

/// One network to write.
#[derive(Debug, Clone, Copy)]
pub struct NetSpec<'a> {
    /// Hidden-layer activation.
    pub activation: Activation,
    /// Layers, input first.
    pub layers: &'a [LayerSpec<'a>],
}

/// A model to write.
#[derive(Debug, Clone, Copy)]
pub struct ModelSpec<'a> {
    /// Latent size.
    pub latent_dim: usize,
    /// Template-Net.
    pub template: NetSpec<'a>,
    /// Deform-Net.
    pub deform: NetSpec<'a>,
}

/// Why [`emit`] could not write a model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum EmitError {
    /// The shapes break a rule or a capacity of the format.
    Format(FormatError),
    /// An array's length does not match its layer's shape.
    ArrayLength {
        /// Which network.
        net: NetKind,
        /// Layer index.
        layer: usize,
    },
    /// Consecutive layers disagree on a width.
    Chain {
        /// Which network.
        net: NetKind,
        /// Layer index.
        layer: usize,
    },
    /// The output buffer is too small.
    BufferTooSmall {
        /// Bytes needed.
        needed: usize,
    },
}

impl fmt::Display for EmitError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            EmitError::Format(e) => write!(f, "{e}"),
            EmitError::ArrayLength { net, layer } => {
                write!(f, "{net} net layer {layer}: an array does not match the layer's shape")
            }
            EmitError::Chain { net, layer } => {
                write!(f, "{net} net layer {layer}: input width differs from the previous output")
            }
            EmitError::BufferTooSmall { needed } => write!(f, "output buffer needs {needed} bytes"),
        }
    }
}

impl core::error::Error for EmitError {}

impl From<FormatError> for EmitError {
    fn from(e: FormatError) -> Self {
        EmitError::Format(e)
    }
}

fn spec_header(spec: &ModelSpec<'_>) -> Result<Header, EmitError> {
    let (t, d) = (spec.template.layers.len(), spec.deform.layers.len());
    if spec.latent_dim > MAX_LATENT {
        return Err(FormatError::LatentTooLarge(spec.latent_dim).into());
    }
    for (net, layers) in [(NetKind::Template, t), (NetKind::Deform, d)] {
        if layers == 0 || layers > MAX_LAYERS {
            return Err(FormatError::BadLayerCount { net, layers }.into());
        }
    }
    for (net, act) in
        [(NetKind::Template, spec.template.activation), (NetKind::Deform, spec.deform.activation)]
    {
        Activation::from_code(act.code(), act.beta(), net)?;
    }
    Ok(Header {
        latent_dim: spec.latent_dim,
        template_layers: t,
        deform_layers: d,
        template_act: spec.template.activation,
        deform_act: spec.deform.activation,
        total_len: 0,
        dims_len: 2 * (t + 1 + d + 1),
    })
}

fn spec_dims(net: NetKind, spec: &NetSpec<'_>) -> Result<[usize; MAX_LAYERS + 1], EmitError> {
    let mut dims = [0usize; MAX_LAYERS + 1];
    for (index, (layer, d)) in spec.layers.iter().zip(dims.iter_mut()).enumerate() {
        *d = layer.in_dim;
        let prev_out = index.checked_sub(1).and_then(|i| spec.layers.get(i)).map(|l| l.out_dim);
        if prev_out.is_some_and(|o| o != layer.in_dim) {
            return Err(EmitError::Chain { net, layer: index });
        }
    }
    if let (Some(last), Some(d)) = (spec.layers.last(), dims.get_mut(spec.layers.len())) {
        *d = last.out_dim;
    }
    Ok(dims)
}

struct Writer<'b> {
    out: &'b mut [u8],
    at: usize,
}

impl Writer<'_> {
    fn bytes(&mut self, b: &[u8]) {
        if let Some(dst) = self.out.get_mut(self.at..self.at + b.len()) {
            dst.copy_from_slice(b);
        }
        self.at += b.len();
    }
    fn f32s(&mut self, v: &[f32]) {
        for x in v {
            self.bytes(&x.to_le_bytes());
        }
    }
    fn pad(&mut self) {
        let target = align(self.at);
        if let Some(dst) = self.out.get_mut(self.at..target) {
            dst.fill(0);
        }
        self.at = target;
    }
    fn rows(&mut self, weights: &[i8], cols: usize, stride: usize) {
        for row in weights.chunks_exact(cols.max(1)) {
            for &w in row {
                self.bytes(&w.to_le_bytes());
            }
            let pad_to = self.at + (stride - cols);
            if let Some(dst) = self.out.get_mut(self.at..pad_to) {
                dst.fill(0);
            }
            self.at = pad_to;
        }
    }
}

fn check_layer(net: NetKind, index: usize, l: &LayerSpec<'_>) -> Result<(), EmitError> {
    let out = l.out_dim;
    let ok = if index == 0 {
        let latent = l.in_dim.saturating_sub(POINT_DIM);
        let latent_ok = match net {
            NetKind::Deform => l.weights.len() == out * latent && l.scales.len() == out,
            NetKind::Template => l.weights.is_empty() && l.scales.is_empty(),
        };
        l.point_weights.len() == 3 * out && latent_ok
    } else {
        l.point_weights.is_empty() && l.weights.len() == out * l.in_dim && l.scales.len() == out
    };
    if ok && l.bias.len() == out {
        Ok(())
    } else {
        Err(EmitError::ArrayLength { net, layer: index })
    }
}

/// Bytes [`emit`] writes for `spec`.
pub fn encoded_len(spec: &ModelSpec<'_>) -> Result<usize, EmitError> {
    let h = spec_header(spec)?;
    let t = spec_dims(NetKind::Template, &spec.template)?;
    let d = spec_dims(NetKind::Deform, &spec.deform)?;
    Ok(layout_len(&h, &t, &d))
}

/// Writes `spec` as a `.tgq` image into `out` and returns its length. Validates the shapes
/// against the format's rules and capacities first; the written image parses with
/// [`Model::parse`] (unless an array holds a non-finite value, which `parse` rejects).
pub fn emit(spec: &ModelSpec<'_>, out: &mut [u8]) -> Result<usize, EmitError> {
    let mut h = spec_header(spec)?;
    let tdims = spec_dims(NetKind::Template, &spec.template)?;
    let ddims = spec_dims(NetKind::Deform, &spec.deform)?;
    let total = layout_len(&h, &tdims, &ddims);
    h.total_len = total;
    if out.len() < total {
        return Err(EmitError::BufferTooSmall { needed: total });
    }
    // Validate the widths exactly as the parser will.
    let mut header = [0u8; FIXED_HEADER_LEN + 2 * 2 * (MAX_LAYERS + 1)];
    {
        let mut w = Writer { out: &mut header, at: 0 };
        w.bytes(&MAGIC);
        w.bytes(&VERSION.to_le_bytes());
        w.bytes(&(spec.latent_dim as u16).to_le_bytes());
        w.bytes(&[h.template_layers as u8, h.template_act.code()]);
        w.bytes(&[h.deform_layers as u8, h.deform_act.code()]);
        w.bytes(&h.template_act.beta().to_le_bytes());
        w.bytes(&h.deform_act.beta().to_le_bytes());
        w.bytes(&(total as u32).to_le_bytes());
        for d in
            tdims.iter().take(h.template_layers + 1).chain(ddims.iter().take(h.deform_layers + 1))
        {
            w.bytes(&(*d as u16).to_le_bytes());
        }
    }
    read_dims(&header, &h)?;
    for (net, s) in [(NetKind::Template, &spec.template), (NetKind::Deform, &spec.deform)] {
        for (index, l) in s.layers.iter().enumerate() {
            check_layer(net, index, l)?;
        }
    }

    let mut w = Writer { out, at: 0 };
    w.bytes(header.get(..FIXED_HEADER_LEN + h.dims_len).unwrap_or(&[]));
    w.pad();
    for (net, s) in [(NetKind::Template, &spec.template), (NetKind::Deform, &spec.deform)] {
        for (index, l) in s.layers.iter().enumerate() {
            if index == 0 {
                w.f32s(l.point_weights);
                w.pad();
                w.f32s(l.bias);
                w.pad();
                if net == NetKind::Deform {
                    let latent = l.in_dim.saturating_sub(POINT_DIM);
                    w.f32s(l.scales);
                    w.pad();
                    w.rows(l.weights, latent, row_stride(latent));
                    w.pad();
                }
            } else {
                w.f32s(l.scales);
                w.pad();
                w.f32s(l.bias);
                w.pad();
                w.rows(l.weights, l.in_dim, row_stride(l.in_dim));
                w.pad();
            }
        }
    }
    let body_len = w.at;
    let crc = crc32(w.out.get(..body_len).unwrap_or(&[]));
    w.bytes(&crc.to_le_bytes());
    Ok(w.at)
}

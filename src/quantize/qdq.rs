//! A float ONNX model rewritten as a static QDQ int8 model.
//!
//! [`plan`] reads the graph and decides what is quantized:
//! - activations: the graph's float input and the outputs of `Conv`, `Add`, `Concat`,
//!   `Relu`, `MaxPool` and `Resize` nodes each get a `QuantizeLinear` (uint8) and a
//!   `DequantizeLinear` after them, so every consumer reads the quantized value. A
//!   `Relu` whose input is a `Conv` or `Add` output read by nothing else is dropped: its
//!   producer is quantized over the ReLU output's range, whose zero point is 0, and the
//!   quantization's clamp at level 0 is the ReLU. `MaxPool` and `Resize` outputs keep
//!   their input's parameters (the values do not change, so an engine may run them on
//!   the uint8 data directly; one whose input stays float gets its own);
//! - weights: each `Conv`'s constant weight becomes int8, symmetric, one scale per
//!   output channel (`DequantizeLinear` axis 0), and its bias int32 with the scale
//!   `input scale x weight scale` and zero point 0;
//! - anything else stays float and reads the dequantized values.
//!
//! This is the layout onnxruntime's graph optimiser fuses into integer kernels
//! (`DequantizeLinear -> Conv -> QuantizeLinear` into one `QLinearConv`, and the same
//! for `Add` and `Concat`); any ONNX runtime with the two ops runs it as written.
//! [`rewrite`] builds the model from the plan and the calibrated parameters.

use std::collections::{BTreeMap, HashMap, HashSet};

use tract_onnx::pb::attribute_proto::AttributeType;
use tract_onnx::pb::tensor_proto::DataType;
use tract_onnx::pb::{AttributeProto, ModelProto, NodeProto, StringStringEntryProto, TensorProto};

use super::calibrate::QParams;

/// Ops whose output is quantized with parameters of its own.
const OWN: [&str; 4] = ["Conv", "Add", "Concat", "Relu"];
/// Ops whose output keeps the parameters of its first input.
const SHARED: [&str; 2] = ["MaxPool", "Resize"];

/// Where an activation's parameters come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Params {
    /// Calibrated on the tensor itself (the name in the float model).
    Own,
    /// Those of another activation (a `MaxPool` or `Resize` input).
    SharedWith(String),
}

/// One quantized activation.
#[derive(Debug, Clone)]
pub struct Activation {
    /// The tensor's name in the float model and in the quantized one (where it is
    /// the `DequantizeLinear` output).
    pub tensor: String,
    /// The node that computes it (its own output, or the input of a dropped `Relu`);
    /// `None` for a graph input.
    producer: Option<usize>,
    /// The producer's output that is renamed (the pre-ReLU tensor when one is dropped).
    produced: String,
    /// Where the parameters come from.
    pub params: Params,
}

/// What [`rewrite`] will quantize.
#[derive(Debug, Clone)]
pub struct Plan {
    /// Activations, in graph order.
    pub activations: Vec<Activation>,
    /// `Relu` nodes folded into their producer's quantization.
    dropped: HashSet<usize>,
    /// `Conv` nodes whose weight is a float initializer.
    convs: Vec<usize>,
    /// Activations that are the graph's outputs (directly or through `Identity`).
    outputs: HashSet<String>,
}

impl Plan {
    /// The float model's tensors to calibrate, in graph order.
    pub fn calibrated(&self) -> Vec<String> {
        self.activations
            .iter()
            .filter(|a| a.params == Params::Own)
            .map(|a| a.tensor.clone())
            .collect()
    }

    /// Convolutions whose weights become int8.
    pub fn convolutions(&self) -> usize {
        self.convs.len()
    }

    /// Whether `tensor` is what the model outputs (its logits), directly or through
    /// `Identity` nodes.
    pub fn is_output(&self, tensor: &str) -> bool {
        self.outputs.contains(tensor)
    }
}

fn default_domain(domain: &str) -> bool {
    domain.is_empty() || domain == "ai.onnx"
}

/// Reads the graph and decides what to quantize, leaving the activations named in
/// `keep_float` float (with their `Relu`, and their consumers reading float). Fails on
/// graphs this rewriting does not handle (opset below 13, a node already quantized, a
/// `keep_float` name that is no activation).
pub fn plan(model: &ModelProto, keep_float: &HashSet<String>) -> Result<Plan, String> {
    let opset = model
        .opset_import
        .iter()
        .find(|o| default_domain(&o.domain))
        .map_or(0, |o| o.version);
    if opset < 13 {
        return Err(format!(
            "expected an ONNX model of opset 13 or later (per-channel DequantizeLinear), found opset {opset}"
        ));
    }
    let graph = model.graph.as_ref().ok_or("expected a graph, found none")?;
    if let Some(n) = graph.node.iter().find(|n| {
        matches!(
            n.op_type.as_str(),
            "QuantizeLinear" | "DequantizeLinear" | "QLinearConv" | "ConvInteger"
        )
    }) {
        return Err(format!(
            "expected a float model, found a {} node ({}): already quantized",
            n.op_type, n.name
        ));
    }
    let initializers: HashSet<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let outputs: HashSet<&str> = graph.output.iter().map(|o| o.name.as_str()).collect();
    let mut consumers: HashMap<&str, Vec<usize>> = HashMap::new();
    for (i, n) in graph.node.iter().enumerate() {
        for input in &n.input {
            consumers.entry(input.as_str()).or_default().push(i);
        }
    }
    let producer: HashMap<&str, usize> = graph
        .node
        .iter()
        .enumerate()
        .flat_map(|(i, n)| n.output.iter().map(move |o| (o.as_str(), i)))
        .collect();
    let ours = |n: &NodeProto| default_domain(&n.domain);
    // A ReLU kept float keeps the tensor before it float too.
    let mut keep_float = keep_float.clone();
    // Relus folded into their producer.
    let mut dropped = HashSet::new();
    let mut fused_into: HashMap<usize, usize> = HashMap::new();
    for (i, n) in graph.node.iter().enumerate() {
        if n.op_type != "Relu" || !ours(n) || n.input.len() != 1 {
            continue;
        }
        let x = n.input[0].as_str();
        let Some(&p) = producer.get(x) else { continue };
        let pn = &graph.node[p];
        let single = consumers.get(x).is_some_and(|c| c == &[i]);
        if ours(pn)
            && matches!(pn.op_type.as_str(), "Conv" | "Add")
            && single
            && !outputs.contains(x)
        {
            if keep_float.contains(&n.output[0]) {
                keep_float.insert(x.to_string());
            } else {
                dropped.insert(i);
                fused_into.insert(p, i);
            }
        }
    }
    let mut activations = Vec::new();
    let mut quantized: HashSet<String> = HashSet::new();
    for input in &graph.input {
        if initializers.contains(input.name.as_str())
            || !is_float(input)
            || keep_float.contains(&input.name)
        {
            continue;
        }
        activations.push(Activation {
            tensor: input.name.clone(),
            producer: None,
            produced: input.name.clone(),
            params: Params::Own,
        });
        quantized.insert(input.name.clone());
    }
    let mut convs = Vec::new();
    for (i, n) in graph.node.iter().enumerate() {
        if !ours(n) || dropped.contains(&i) || n.output.is_empty() {
            continue;
        }
        let op = n.op_type.as_str();
        // A convolution whose input stays float stays float: its weights too.
        if op == "Conv"
            && n.input
                .get(1)
                .is_some_and(|w| initializers.contains(w.as_str()))
            && n.input.first().is_some_and(|x| quantized.contains(x))
        {
            convs.push(i);
        }
        let params =
            if SHARED.contains(&op) && n.input.first().is_some_and(|x| quantized.contains(x)) {
                Params::SharedWith(n.input[0].clone())
            } else if OWN.contains(&op) || SHARED.contains(&op) {
                Params::Own
            } else {
                continue;
            };
        let tensor = match fused_into.get(&i) {
            Some(&relu) => graph.node[relu].output[0].clone(),
            None => n.output[0].clone(),
        };
        if keep_float.contains(&tensor) {
            continue;
        }
        quantized.insert(tensor.clone());
        activations.push(Activation {
            tensor,
            producer: Some(i),
            produced: n.output[0].clone(),
            params,
        });
    }
    let known: HashSet<&str> = graph
        .input
        .iter()
        .map(|i| i.name.as_str())
        .chain(
            graph
                .node
                .iter()
                .flat_map(|n| n.output.iter().map(String::as_str)),
        )
        .collect();
    if let Some(name) = keep_float.iter().find(|t| !known.contains(t.as_str())) {
        return Err(format!(
            "expected a tensor of the model to keep float, found {name}, which the graph has not"
        ));
    }
    // The outputs, and what reaches them through Identity nodes.
    let mut reach: HashSet<String> = outputs.iter().map(|s| s.to_string()).collect();
    for n in graph.node.iter().rev() {
        if n.op_type == "Identity" && n.output.first().is_some_and(|o| reach.contains(o)) {
            reach.extend(n.input.first().cloned());
        }
    }
    let outputs = activations
        .iter()
        .filter(|a| reach.contains(&a.tensor))
        .map(|a| a.tensor.clone())
        .collect();
    Ok(Plan {
        activations,
        dropped,
        convs,
        outputs,
    })
}

fn is_float(v: &tract_onnx::pb::ValueInfoProto) -> bool {
    use tract_onnx::pb::type_proto::Value;
    match v.r#type.as_ref().and_then(|t| t.value.as_ref()) {
        Some(Value::TensorType(t)) => t.elem_type == DataType::Float as i32,
        _ => false,
    }
}

/// The float values of an initializer.
pub fn floats(t: &TensorProto) -> Result<Vec<f32>, String> {
    if t.data_type != DataType::Float as i32 {
        return Err(format!(
            "initializer {}: expected float32 data, found data type {}",
            t.name, t.data_type
        ));
    }
    if !t.float_data.is_empty() {
        return Ok(t.float_data.clone());
    }
    if !t.raw_data.len().is_multiple_of(4) {
        return Err(format!(
            "initializer {}: expected raw float32 data, found {} bytes",
            t.name,
            t.raw_data.len()
        ));
    }
    Ok(t.raw_data
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}

fn tensor(name: String, dtype: DataType, dims: Vec<i64>, raw: Vec<u8>) -> TensorProto {
    TensorProto {
        name,
        data_type: dtype as i32,
        dims,
        raw_data: raw,
        ..Default::default()
    }
}

fn node(
    op: &str,
    name: String,
    inputs: Vec<String>,
    outputs: Vec<String>,
    axis: Option<i64>,
) -> NodeProto {
    NodeProto {
        op_type: op.into(),
        name,
        input: inputs,
        output: outputs,
        attribute: axis
            .map(|a| AttributeProto {
                name: "axis".into(),
                r#type: AttributeType::Int as i32,
                i: a,
                ..Default::default()
            })
            .into_iter()
            .collect(),
        ..Default::default()
    }
}

/// How many int8 levels a weight may use.
///
/// x86 processors without VNNI (AVX2, or AVX-512 before Cascade Lake) multiply uint8
/// activations by int8 weights with an instruction that adds two products into a
/// saturating int16: 255 x 127 x 2 overflows it, and onnxruntime's integer kernels
/// then give wrong sums. Weights within [-63, 63] (7 bits) cannot overflow (255 x 63 x 2
/// = 32,130), at the cost of twice the weight step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum WeightRange {
    /// [-63, 63]: right on every processor.
    #[default]
    Reduced,
    /// [-127, 127]: finer, for processors with VNNI or AMX, ARM, or tract alone.
    Full,
}

impl WeightRange {
    /// The largest level.
    pub fn max_level(self) -> i8 {
        match self {
            Self::Reduced => 63,
            Self::Full => 127,
        }
    }

    /// The range's name, as the flag spells it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Reduced => "reduced",
            Self::Full => "full",
        }
    }
}

/// An int8 weight, per output channel: the levels and one scale a channel.
#[derive(Debug, Clone, PartialEq)]
pub struct Int8Weight {
    /// `round(w / scale[o])` in [-max, max] of the [`WeightRange`].
    pub levels: Vec<i8>,
    /// One scale per output channel.
    pub scales: Vec<f32>,
}

/// Symmetric per-channel int8 of a weight laid out `[out, ...]`, within `range`.
pub fn quantize_weight(w: &[f32], out_channels: usize, range: WeightRange) -> Int8Weight {
    let top = f32::from(range.max_level());
    let per = w.len() / out_channels.max(1);
    let mut levels = Vec::with_capacity(w.len());
    let mut scales = Vec::with_capacity(out_channels);
    for c in w.chunks(per.max(1)) {
        let max = c.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let scale = if max > 0.0 { max / top } else { 1.0 };
        levels.extend(c.iter().map(|v| (v / scale).round().clamp(-top, top) as i8));
        scales.push(scale);
    }
    Int8Weight { levels, scales }
}

/// The QDQ model: `model` with the plan's activations quantized by `params` (one for
/// each [`Plan::calibrated`] tensor) and its convolutions' weights made int8;
/// `metadata` is added to the model's own.
pub fn rewrite(
    model: &ModelProto,
    plan: &Plan,
    calibrated: &HashMap<String, QParams>,
    weights: WeightRange,
    metadata: &BTreeMap<String, String>,
) -> Result<ModelProto, String> {
    let mut out = model.clone();
    let graph = out.graph.as_mut().ok_or("expected a graph, found none")?;
    // Parameters of every activation (shared ones resolved in graph order).
    let mut params: HashMap<String, QParams> = HashMap::new();
    for a in &plan.activations {
        let p = match &a.params {
            Params::Own => calibrated.get(&a.tensor).copied(),
            Params::SharedWith(t) => params.get(t).copied(),
        }
        .ok_or_else(|| format!("no calibration for tensor {}", a.tensor))?;
        params.insert(a.tensor.clone(), p);
    }
    let init: HashMap<String, TensorProto> = graph
        .initializer
        .iter()
        .map(|t| (t.name.clone(), t.clone()))
        .collect();
    let mut new_init: Vec<TensorProto> = Vec::new();
    let q_dq = |name: &str, from: String, p: QParams, new_init: &mut Vec<TensorProto>| {
        let (s, z) = (format!("{name}_scale"), format!("{name}_zero_point"));
        new_init.push(tensor_f32(s.clone(), vec![], &[p.scale]));
        new_init.push(tensor(
            z.clone(),
            DataType::Uint8,
            vec![],
            vec![p.zero_point],
        ));
        let q = format!("{name}_quantized");
        [
            node(
                "QuantizeLinear",
                format!("{name}_QuantizeLinear"),
                vec![from, s.clone(), z.clone()],
                vec![q.clone()],
                None,
            ),
            node(
                "DequantizeLinear",
                format!("{name}_DequantizeLinear"),
                vec![q, s, z],
                vec![name.to_string()],
                None,
            ),
        ]
    };
    let by_producer: HashMap<usize, &Activation> = plan
        .activations
        .iter()
        .filter_map(|a| a.producer.map(|p| (p, a)))
        .collect();
    let convs: HashSet<usize> = plan.convs.iter().copied().collect();
    let mut nodes: Vec<NodeProto> = Vec::new();
    // Graph inputs: consumers read `{input}_dequantized`.
    let mut renamed_inputs: HashMap<String, String> = HashMap::new();
    for a in plan.activations.iter().filter(|a| a.producer.is_none()) {
        let read = format!("{}_dequantized", a.tensor);
        let mut pair = q_dq(&read, a.tensor.clone(), params[&a.tensor], &mut new_init);
        // The pair's names stay those of the input.
        pair[0].name = format!("{}_QuantizeLinear", a.tensor);
        pair[1].name = format!("{}_DequantizeLinear", a.tensor);
        nodes.extend(pair);
        // A convolution reading it finds its scale under the name it reads.
        params.insert(read.clone(), params[&a.tensor]);
        renamed_inputs.insert(a.tensor.clone(), read);
    }
    let mut used: HashSet<String> = HashSet::new();
    for (i, n) in graph.node.iter().enumerate() {
        if plan.dropped.contains(&i) {
            continue;
        }
        let mut n = n.clone();
        for input in n.input.iter_mut() {
            if let Some(r) = renamed_inputs.get(input) {
                *input = r.clone();
            }
        }
        if convs.contains(&i) {
            let w = &init[&n.input[1]];
            let out_channels = *w
                .dims
                .first()
                .ok_or_else(|| format!("weight {} has no dims", w.name))?
                as usize;
            let q = quantize_weight(&floats(w)?, out_channels, weights);
            let base = w.name.clone();
            let wd = format!("{base}_dequantized");
            if used.insert(base.clone()) {
                let levels = q.levels.iter().map(|&l| l as u8).collect();
                per_channel(
                    &base,
                    (DataType::Int8, w.dims.clone(), levels),
                    &q.scales,
                    &mut new_init,
                    &mut nodes,
                );
            }
            n.input[1] = wd;
            // The bias in int32 at input scale x weight scale, when the input is quantized.
            let input_scale = params.get(&n.input[0]).map(|p| p.scale);
            if let (Some(b), Some(s_in)) = (
                n.input.get(2).filter(|b| init.contains_key(*b)).cloned(),
                input_scale,
            ) {
                let bias = floats(&init[&b])?;
                let scales: Vec<f32> = q.scales.iter().map(|s| s * s_in).collect();
                let levels: Vec<u8> = bias
                    .iter()
                    .zip(&scales)
                    .flat_map(|(v, s)| {
                        ((v / s).round().clamp(i32::MIN as f32, i32::MAX as f32) as i32)
                            .to_le_bytes()
                    })
                    .collect();
                let name = format!("{b}_{i}");
                let dims = vec![bias.len() as i64];
                n.input[2] = per_channel(
                    &name,
                    (DataType::Int32, dims, levels),
                    &scales,
                    &mut new_init,
                    &mut nodes,
                );
            }
        }
        match by_producer.get(&i) {
            Some(a) => {
                let from = format!("{}_float", a.tensor);
                for o in n.output.iter_mut() {
                    if *o == a.produced {
                        *o = from.clone();
                    }
                }
                let pair = q_dq(&a.tensor, from, params[&a.tensor], &mut new_init);
                nodes.push(n);
                nodes.extend(pair);
            }
            None => nodes.push(n),
        }
    }
    // Float weights that nothing reads any more go.
    let read: HashSet<&str> = nodes
        .iter()
        .flat_map(|n| n.input.iter().map(String::as_str))
        .collect();
    let mut initializer: Vec<TensorProto> = graph
        .initializer
        .iter()
        .filter(|t| read.contains(t.name.as_str()))
        .cloned()
        .collect();
    initializer.extend(new_init);
    graph.initializer = initializer;
    graph.node = nodes;
    // Shapes of renamed tensors would be stale; runtimes infer them.
    graph.value_info.clear();
    for (key, value) in metadata {
        out.metadata_props.retain(|e| &e.key != key);
        out.metadata_props.push(StringStringEntryProto {
            key: key.clone(),
            value: value.clone(),
        });
    }
    Ok(out)
}

/// Per-channel levels `(type, dims, little-endian bytes)` of `name` with one scale a
/// channel and zero points of 0 (the zeros in the levels' type), and the
/// `DequantizeLinear` (axis 0) that reads them: its output's name.
fn per_channel(
    name: &str,
    (dtype, dims, levels): (DataType, Vec<i64>, Vec<u8>),
    scales: &[f32],
    new_init: &mut Vec<TensorProto>,
    nodes: &mut Vec<NodeProto>,
) -> String {
    let width = if dtype == DataType::Int32 { 4 } else { 1 };
    let channels = scales.len();
    let (q, s, z, d) = (
        format!("{name}_quantized"),
        format!("{name}_scale"),
        format!("{name}_zero_point"),
        format!("{name}_dequantized"),
    );
    new_init.push(tensor(q.clone(), dtype, dims, levels));
    new_init.push(tensor_f32(s.clone(), vec![channels as i64], scales));
    new_init.push(tensor(
        z.clone(),
        dtype,
        vec![channels as i64],
        vec![0; width * channels],
    ));
    nodes.push(node(
        "DequantizeLinear",
        format!("{name}_DequantizeLinear"),
        vec![q, s, z],
        vec![d.clone()],
        Some(0),
    ));
    d
}

fn tensor_f32(name: String, dims: Vec<i64>, v: &[f32]) -> TensorProto {
    tensor(
        name,
        DataType::Float,
        dims,
        v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    fn shipped() -> ModelProto {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/models/unet_sim.onnx");
        let bytes = std::fs::read(path).expect("the shipped model");
        ModelProto::decode(&bytes[..]).expect("ONNX")
    }

    #[test]
    fn the_shipped_unet_is_planned_with_its_relus_folded_into_the_quantization() {
        let model = shipped();
        let plan = plan(&model, &HashSet::new()).expect("plan");
        assert_eq!(plan.convolutions(), 31);
        assert_eq!(
            plan.dropped.len(),
            27,
            "every ReLU follows a Conv or an Add"
        );
        assert_eq!(plan.activations.len(), 50);
        let shared = plan
            .activations
            .iter()
            .filter(|a| a.params != Params::Own)
            .count();
        assert_eq!(shared, 6, "a MaxPool and five Resizes");
        assert_eq!(plan.calibrated().len(), 44);
        let outputs: Vec<&Activation> = plan
            .activations
            .iter()
            .filter(|a| plan.is_output(&a.tensor))
            .collect();
        assert_eq!(outputs.len(), 1, "the logits, behind an Identity");

        let params: HashMap<String, QParams> = plan
            .calibrated()
            .into_iter()
            .map(|t| (t, QParams::of_range(-1.0, 1.0)))
            .collect();
        let q =
            rewrite(&model, &plan, &params, WeightRange::Full, &BTreeMap::new()).expect("rewrite");
        let g = q.graph.as_ref().expect("graph");
        assert!(g.node.iter().all(|n| n.op_type != "Relu"));
        assert_eq!(g.output[0].name, "logits");
        let dq: HashSet<&str> = g
            .node
            .iter()
            .filter(|n| n.op_type == "DequantizeLinear")
            .map(|n| n.output[0].as_str())
            .collect();
        for conv in g.node.iter().filter(|n| n.op_type == "Conv") {
            assert!(
                conv.input.iter().all(|i| dq.contains(i.as_str())),
                "{conv:?}"
            );
        }
        assert_eq!(
            g.node
                .iter()
                .filter(|n| n.op_type == "QuantizeLinear")
                .count(),
            50
        );
    }

    #[test]
    fn activations_kept_float_keep_their_relu_and_their_convolution() {
        let model = shipped();
        let first_relu = "t4".to_string();
        let plan =
            plan(&model, &HashSet::from([first_relu.clone(), "image".into()])).expect("plan");
        assert_eq!(plan.dropped.len(), 26);
        assert_eq!(
            plan.convolutions(),
            30,
            "the first convolution reads the float image"
        );
        assert!(
            plan.activations
                .iter()
                .all(|a| a.tensor != first_relu && a.tensor != "image")
        );
        let err = super::plan(&model, &HashSet::from(["t999".to_string()])).unwrap_err();
        assert!(err.contains("t999"), "{err}");
    }

    #[test]
    fn per_channel_weights_use_the_full_symmetric_range() {
        let w = [0.5, -0.25, 0.125, 0.0, 0.0, 0.0, -2.0, 1.0, 0.5];
        let q = quantize_weight(&w, 3, WeightRange::Full);
        assert_eq!(q.scales.len(), 3);
        assert!((q.scales[0] - 0.5 / 127.0).abs() < 1e-9);
        assert_eq!(q.scales[1], 1.0, "an all-zero channel");
        assert_eq!(&q.levels[..3], &[127, -64, 32]);
        assert_eq!(&q.levels[3..6], &[0, 0, 0]);
        assert_eq!(&q.levels[6..], &[-127, 64, 32]);
        for (i, &l) in q.levels.iter().enumerate() {
            let back = f32::from(l) * q.scales[i / 3];
            assert!((back - w[i]).abs() <= q.scales[i / 3] / 2.0 + 1e-7);
        }
    }

    #[test]
    fn reduced_weights_cannot_overflow_a_pair_of_uint8_products() {
        let w = [0.63, -0.32, 0.16, -1.26, 0.64, 0.32];
        let q = quantize_weight(&w, 2, WeightRange::Reduced);
        assert!((q.scales[0] - 0.01).abs() < 1e-7);
        assert_eq!(&q.levels[..3], &[63, -32, 16]);
        assert_eq!(&q.levels[3..], &[-63, 32, 16]);
        // Two products of the largest activation level with the largest weights, as
        // a non-VNNI kernel adds them into an int16, stay inside it.
        let top = i32::from(*q.levels.iter().max_by_key(|l| l.unsigned_abs()).unwrap());
        assert!(255 * top.abs() * 2 <= i32::from(i16::MAX));
        let full = quantize_weight(&w, 2, WeightRange::Full);
        assert!(255 * i32::from(full.levels[0]) * 2 > i32::from(i16::MAX));
    }
}

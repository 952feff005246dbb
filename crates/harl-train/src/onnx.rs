//! The frozen encoder as an ONNX graph, and that graph run by tract.
//!
//! burn trains the encoder; tract runs the frozen one, because its convolutions are
//! several times faster on these CPUs than burn's (README "harl-train": the features of
//! a frame and the collision test are mostly this forward pass). The graph is built from
//! the burn module's weights with the ONNX protobuf types tract-onnx ships: batch norms
//! folded into the convolutions before them, then
//!
//! ```text
//! image [N, 1, S, S] -> Conv7x7/2 Relu MaxPool3/2 (Conv3x3 Relu Conv3x3 Add Relu) x 2 = Z_c
//! Z_c * gain [N, 1, S/4, S/4]                          (attention; ones for the plain cube)
//!   -> Conv1x1 MaxPool(k) MaxPool(G / F)               = code     [N, C, F, F]
//! ```
//!
//! opset 13. A test holds tract's rows to burn's within 1e-4.

use std::sync::Arc;

use prost::Message;
use tract_onnx::pb::attribute_proto::AttributeType;
use tract_onnx::pb::tensor_proto::DataType;
use tract_onnx::pb::tensor_shape_proto::{Dimension, dimension};
use tract_onnx::pb::type_proto::{self, Value};
use tract_onnx::pb::{
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto,
    TensorShapeProto, TypeProto, ValueInfoProto,
};
use tract_onnx::prelude::*;

use burn::nn::BatchNorm;
use burn::nn::conv::Conv2d;

use crate::encoder::{AutoEncoder, EncoderConfig};
use crate::nets::values;

/// A graph under construction (the encoder's here, the UNet's in
/// [`crate::segment::export`]).
#[derive(Default)]
pub(crate) struct Graph {
    pub(crate) nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    count: usize,
}

fn ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Ints as i32,
        ints: v.to_vec(),
        ..Default::default()
    }
}

pub(crate) fn value_info(name: &str, dims: &[Option<i64>]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| Dimension {
            value: Some(match d {
                Some(v) => dimension::Value::DimValue(*v),
                None => dimension::Value::DimParam("N".into()),
            }),
            ..Default::default()
        })
        .collect();
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            value: Some(Value::TensorType(type_proto::Tensor {
                elem_type: DataType::Float as i32,
                shape: Some(TensorShapeProto { dim }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

impl Graph {
    pub(crate) fn constant(&mut self, dims: &[usize], data: Vec<f32>) -> String {
        self.count += 1;
        let name = format!("w{}", self.count);
        self.initializers.push(TensorProto {
            name: name.clone(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: DataType::Float as i32,
            float_data: data,
            ..Default::default()
        });
        name
    }

    pub(crate) fn node(
        &mut self,
        op: &str,
        inputs: &[&str],
        attribute: Vec<AttributeProto>,
    ) -> String {
        self.count += 1;
        let out = format!("t{}", self.count);
        self.nodes.push(NodeProto {
            name: format!("{op}_{}", self.count),
            op_type: op.into(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.clone()],
            attribute,
            ..Default::default()
        });
        out
    }

    /// A convolution with its batch norm folded in (or its own bias).
    pub(crate) fn conv(&mut self, x: &str, conv: &Conv2d, bn: Option<&BatchNorm>) -> String {
        let [o, i, kh, kw] = conv.weight.val().dims();
        let mut w = values(conv.weight.val());
        let mut b = match &conv.bias {
            Some(b) => values(b.val()),
            None => vec![0.0; o],
        };
        if let Some(bn) = bn {
            let gamma = values(bn.gamma.val());
            let beta = values(bn.beta.val());
            let mean = values(bn.running_mean.value());
            let var = values(bn.running_var.value());
            let per = i * kh * kw;
            for c in 0..o {
                let scale = gamma[c] / (var[c] + bn.epsilon as f32).sqrt();
                for v in &mut w[c * per..(c + 1) * per] {
                    *v *= scale;
                }
                b[c] = beta[c] + (b[c] - mean[c]) * scale;
            }
        }
        let wn = self.constant(&[o, i, kh, kw], w);
        let bn_ = self.constant(&[o], b);
        let [sh, sw] = conv.stride;
        let (ph, pw) = (kh as i64 / 2, kw as i64 / 2);
        debug_assert!(kh % 2 == 1 && kw % 2 == 1, "odd kernels, padded by half");
        self.node(
            "Conv",
            &[x, &wn, &bn_],
            vec![
                ints("kernel_shape", &[kh as i64, kw as i64]),
                ints("strides", &[sh as i64, sw as i64]),
                ints("pads", &[ph, pw, ph, pw]),
            ],
        )
    }

    pub(crate) fn max_pool(&mut self, x: &str, k: usize, stride: usize, pad: usize) -> String {
        let (k, s, p) = (k as i64, stride as i64, pad as i64);
        self.node(
            "MaxPool",
            &[x],
            vec![
                ints("kernel_shape", &[k, k]),
                ints("strides", &[s, s]),
                ints("pads", &[p, p, p, p]),
            ],
        )
    }
}

impl Graph {
    /// Nearest-neighbour upsampling by 2 on both spatial axes.
    pub(crate) fn upsample2(&mut self, x: &str) -> String {
        let scales = self.constant(&[4], vec![1.0, 1.0, 2.0, 2.0]);
        let mode = AttributeProto {
            name: "mode".into(),
            r#type: AttributeType::String as i32,
            s: b"nearest".to_vec(),
            ..Default::default()
        };
        self.node("Resize", &[x, "", &scales], vec![mode])
    }

    /// `a` and `b` joined along the channels.
    pub(crate) fn concat(&mut self, a: &str, b: &str) -> String {
        let axis = AttributeProto {
            name: "axis".into(),
            r#type: AttributeType::Int as i32,
            i: 1,
            ..Default::default()
        };
        self.node("Concat", &[a, b], vec![axis])
    }

    /// The finished model as ONNX bytes (opset 13), `from` renamed to the output.
    pub(crate) fn finish(
        mut self,
        name: &str,
        inputs: Vec<ValueInfoProto>,
        outputs: Vec<(String, ValueInfoProto)>,
        metadata: Vec<(String, String)>,
    ) -> Vec<u8> {
        for (from, info) in &outputs {
            self.nodes.push(NodeProto {
                name: format!("out_{}", info.name),
                op_type: "Identity".into(),
                input: vec![from.clone()],
                output: vec![info.name.clone()],
                ..Default::default()
            });
        }
        let graph = GraphProto {
            name: name.into(),
            node: self.nodes,
            initializer: self.initializers,
            input: inputs,
            output: outputs.into_iter().map(|(_, info)| info).collect(),
            ..Default::default()
        };
        ModelProto {
            ir_version: 7,
            opset_import: vec![OperatorSetIdProto {
                domain: String::new(),
                version: 13,
            }],
            producer_name: "harl-train".into(),
            producer_version: env!("CARGO_PKG_VERSION").into(),
            graph: Some(graph),
            metadata_props: metadata
                .into_iter()
                .map(|(key, value)| tract_onnx::pb::StringStringEntryProto { key, value })
                .collect(),
            ..Default::default()
        }
        .encode_to_vec()
    }
}

/// The featurizer's graph of `model` (shape `c`) as ONNX bytes: inputs `image`, `gain`;
/// output `code`.
pub fn export(model: &AutoEncoder, c: &EncoderConfig) -> Vec<u8> {
    let parts = model.parts();
    let mut g = Graph::default();
    let mut h = g.conv("image", parts.stem, Some(parts.stem_bn));
    h = g.node("Relu", &[&h], vec![]);
    h = g.max_pool(&h, 3, 2, 1);
    for (c1, b1, c2, b2) in parts.blocks {
        let a = g.conv(&h, c1, Some(b1));
        let a = g.node("Relu", &[&a], vec![]);
        let a = g.conv(&a, c2, Some(b2));
        let a = g.node("Add", &[&a, &h], vec![]);
        h = g.node("Relu", &[&a], vec![]);
    }
    let z = g.node("Mul", &[&h, "gain"], vec![]);
    let k = c.cube() / c.grid;
    let r = g.conv(&z, parts.reduce, None);
    let code = g.max_pool(&r, k, k, 0);
    let k = c.grid / c.feature_grid;
    let code = g.max_pool(&code, k, k, 0);
    let (s, cube) = (c.input as i64, c.cube() as i64);
    let (ch, side) = (c.code_channels as i64, c.feature_grid as i64);
    g.finish(
        "harl_encoder",
        vec![
            value_info("image", &[None, Some(1), Some(s), Some(s)]),
            value_info("gain", &[None, Some(1), Some(cube), Some(cube)]),
        ],
        vec![(
            code,
            value_info("code", &[None, Some(ch), Some(side), Some(side)]),
        )],
        Vec::new(),
    )
}

/// The exported graph, optimised by tract for one frame a run.
pub struct TractEncoder {
    plan: Arc<TypedSimplePlan>,
    config: EncoderConfig,
}

fn first_line(e: impl std::fmt::Display) -> String {
    e.to_string().lines().next().unwrap_or_default().to_string()
}

impl TractEncoder {
    /// Prepares `onnx` (from [`export`]) for frames of shape `config`.
    pub fn new(onnx: &[u8], config: &EncoderConfig) -> Result<Self, String> {
        let (s, cube) = (config.input, config.cube());
        let plan = tract_onnx::onnx()
            .model_for_read(&mut &onnx[..])
            .and_then(|m| m.with_input_fact(0, f32::fact([1, 1, s, s]).into()))
            .and_then(|m| m.with_input_fact(1, f32::fact([1, 1, cube, cube]).into()))
            .and_then(|m| m.into_optimized())
            .and_then(|m| m.into_runnable())
            .map_err(|e| format!("the encoder's ONNX graph: {}", first_line(e)))?;
        Ok(Self {
            plan,
            config: config.clone(),
        })
    }

    /// A session for one thread.
    pub fn session(&self) -> Result<EncoderSession, String> {
        let state = TypedSimpleState::new(&self.plan)
            .map_err(|e| format!("the encoder's ONNX graph: {}", first_line(e)))?;
        Ok(EncoderSession {
            state,
            input: self.config.input,
            cube: self.config.cube(),
        })
    }
}

/// One thread's running state of a [`TractEncoder`].
pub struct EncoderSession {
    state: TypedSimpleState,
    input: usize,
    cube: usize,
}

impl EncoderSession {
    /// The code of one frame (`input^2` floats) under `gain`
    /// (`cube^2` floats), appended to `out`.
    pub fn run(&mut self, image: &[f32], gain: &[f32], out: &mut Vec<f32>) -> Result<(), String> {
        let err = |e: TractError| format!("the encoder's ONNX graph: {}", first_line(e));
        let (s, cube) = (self.input, self.cube);
        let x = Tensor::from_shape(&[1, 1, s, s], image).map_err(err)?;
        let g = Tensor::from_shape(&[1, 1, cube, cube], gain).map_err(err)?;
        let result = self.state.run(tvec![x.into(), g.into()]).map_err(err)?;
        for t in result.iter() {
            let plain = t.try_as_plain_ram().map_err(err)?;
            out.extend_from_slice(plain.as_slice::<f32>().map_err(err)?);
        }
        Ok(())
    }
}

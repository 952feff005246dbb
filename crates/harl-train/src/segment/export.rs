//! The trained UNet as an ONNX model under harl's model contract: input `image`
//! [N, 1, S, S] float32 (harl's normalised grey), output `logits` [N, K, S, S], opset 13,
//! batch norms folded into the convolutions before them (their running statistics:
//! the model in inference mode). The same graph as `tools/make_unet.py` writes, so
//! both engines harl runs (tract, onnxruntime) take it.

use super::unet::{ConvBn, Unet, UnetConfig};
use crate::onnx::{Graph, value_info};

fn conv_bn(g: &mut Graph, x: &str, c: &ConvBn, relu: bool) -> String {
    let y = g.conv(x, &c.conv, Some(&c.bn));
    if relu {
        g.node("Relu", &[&y], vec![])
    } else {
        y
    }
}

/// The ONNX bytes of `model` (shape `c`); `metadata` goes into the model's properties.
pub fn export(model: &Unet, c: &UnetConfig, metadata: Vec<(String, String)>) -> Vec<u8> {
    let mut g = Graph::default();
    let f1 = conv_bn(&mut g, "image", &model.stem, true);
    let mut h = g.max_pool(&f1, 3, 2, 1);
    let mut features = Vec::new();
    for pair in model.blocks.chunks(2) {
        for b in pair {
            let a = conv_bn(&mut g, &h, &b.c1, true);
            let a = conv_bn(&mut g, &a, &b.c2, false);
            let skip = match &b.down {
                Some(d) => conv_bn(&mut g, &h, d, false),
                None => h.clone(),
            };
            let sum = g.node("Add", &[&a, &skip], vec![]);
            h = g.node("Relu", &[&sum], vec![]);
        }
        features.push(h.clone());
    }
    let f5 = features.pop().expect("four stages");
    let mut skips: Vec<Option<String>> = features.into_iter().rev().map(Some).collect();
    skips.push(Some(f1));
    skips.push(c.input_skip.then(|| "image".to_string()));
    let mut y = f5;
    for (up, skip) in model.ups.iter().zip(skips) {
        y = g.upsample2(&y);
        if let Some(s) = skip {
            y = g.concat(&y, &s);
        }
        y = conv_bn(&mut g, &y, &up.c1, true);
        y = conv_bn(&mut g, &y, &up.c2, true);
    }
    let logits = g.conv(&y, &model.head, None);
    let (s, k) = (c.input as i64, c.classes as i64);
    g.finish(
        "harl_resnet18_unet",
        vec![value_info("image", &[None, Some(1), Some(s), Some(s)])],
        vec![(
            logits,
            value_info("logits", &[None, Some(k), Some(s), Some(s)]),
        )],
        metadata,
    )
}

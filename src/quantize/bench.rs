//! `harl bench --model FLOAT.onnx --quantized INT8.onnx`: a float32 model and its int8
//! version side by side in one run, on each engine: bare inference and `harl label`
//! end to end (the two models' runs interleaved, the best of `--runs` each), and how
//! alike the two label a log (pixels of the maps, unsafe flags).

use std::collections::HashMap;
use std::path::Path;

use crate::bench::{BenchArgs, bare_inference, label_with_model};
use crate::config::Config;
use crate::decode::{ChannelDecoder, Decoded, Role};
use crate::error::Error;
use crate::mcap_io::walk::{self, Record};
use crate::segment::engine::{EngineKind, find_ort_library, load};

/// The CPU's model name (`/proc/cpuinfo`), for the figures' context.
pub fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

/// Each labelled frame's map and unsafe flag in a `harl label --write-semantic` output.
fn labelled(path: &Path, config: &Config) -> Result<HashMap<u64, (Vec<u8>, bool)>, Error> {
    let file = path.display().to_string();
    let (maps_topic, reward_topic) = (&config.topics.semantic_out, &config.topics.reward);
    let mut decoder: Option<ChannelDecoder> = None;
    let mut out: HashMap<u64, (Vec<u8>, bool)> = HashMap::new();
    let bad = |what: String| Error::Invalid {
        file: file.clone(),
        what,
    };
    walk::each(path, &mut |r| {
        match r {
            Record::Channel(c) if &c.topic == maps_topic => {
                decoder = Some(
                    ChannelDecoder::new(
                        Role::Semantic,
                        &c.topic,
                        &c.encoding,
                        c.schema.as_ref(),
                        config,
                    )
                    .map_err(|e| bad(e.to_string()))?,
                );
            }
            Record::Message(c, t, data) if &c.topic == maps_topic => {
                if let Some(Decoded::Map(m)) = decoder
                    .as_ref()
                    .map(|d| d.decode(t, data))
                    .transpose()
                    .map_err(|e| bad(e.to_string()))?
                {
                    out.entry(t).or_default().0 = m.data.to_vec();
                }
            }
            Record::Message(c, t, data) if &c.topic == reward_topic => {
                let l = crate::label_codec::decode(&c.encoding, data)
                    .map_err(|e| bad(format!("{reward_topic} at {t} ns: {e}")))?;
                out.entry(t).or_default().1 = l.r#unsafe;
            }
            _ => {}
        }
        Ok(())
    })?;
    Ok(out)
}

/// Agreement of two labelled copies of one log: (pixels alike, pixels, flags alike,
/// frames), over the frames both labelled.
pub fn compare_labelled(
    a: &Path,
    b: &Path,
    config: &Config,
) -> Result<(u64, u64, u64, u64), Error> {
    let (la, lb) = (labelled(a, config)?, labelled(b, config)?);
    let (mut same, mut pixels, mut flags, mut frames) = (0u64, 0u64, 0u64, 0u64);
    for (t, (ma, fa)) in &la {
        let Some((mb, fb)) = lb.get(t) else { continue };
        frames += 1;
        flags += u64::from(fa == fb);
        if ma.len() == mb.len() {
            same += ma.iter().zip(mb).filter(|(x, y)| x == y).count() as u64;
            pixels += ma.len() as u64;
        }
    }
    Ok((same, pixels, flags, frames))
}

fn line(what: &str, float: f64, int8: f64) {
    println!(
        "{what:<50} {float:>9.2} {int8:>9.2} {:>8.2}x",
        int8 / float.max(1e-9)
    );
}

/// The side-by-side table.
pub fn run(args: &BenchArgs, float: &Path, int8: &Path, log: &Path) -> Result<(), Error> {
    let threads = args.model_threads();
    let config = Config::default();
    let frames = crate::segment::preprocess::normalised_input(
        &crate::segment::preprocess::Grey {
            width: 224,
            height: 224,
            data: crate::synth::scene(30, 0),
        },
        224,
        &config.model,
    );
    let runs = args.runs.max(1);
    println!(
        "{} (float32) against {} (int8) on {}, {threads} threads, {}",
        float.display(),
        int8.display(),
        log.display(),
        cpu_name()
    );
    println!(
        "{:<50} {:>9} {:>9} {:>9}",
        "frames/s", "float32", "int8", "ratio"
    );
    let ort_lib = find_ort_library(args.ort_lib.as_deref());
    let mut engines: Vec<(&str, Option<&Path>)> = Vec::new();
    if let (true, Some(lib)) = (cfg!(feature = "onnxruntime"), &ort_lib) {
        engines.push(("onnxruntime", Some(lib.path.as_path())));
    }
    engines.push(("tract", None));
    let bare_runs = args.model_frames() as usize;
    for (engine, lib) in &engines {
        let kind = if *engine == "tract" {
            EngineKind::Tract
        } else {
            EngineKind::Onnxruntime
        };
        let a = load(kind, float, &config, *lib)?.engine;
        let b = load(kind, int8, &config, *lib)?.engine;
        let (mut fa, mut fb) = (0.0f64, 0.0f64);
        for _ in 0..runs {
            fa = fa.max(bare_inference(a.as_ref(), &frames, threads, bare_runs)?);
            fb = fb.max(bare_inference(b.as_ref(), &frames, threads, bare_runs)?);
        }
        line(
            &format!("{engine} bare, {threads} one-thread sessions"),
            fa,
            fb,
        );
    }
    for (engine, lib) in &engines {
        let (oa, ob) = (
            args.dir.join(format!("float32-{engine}.mcap")),
            args.dir.join(format!("int8-{engine}.mcap")),
        );
        let (mut fa, mut fb) = (0.0f64, 0.0f64);
        for _ in 0..runs {
            fa = fa.max(
                label_with_model(log, &oa, float, engine, threads, *lib)?
                    .0
                    .fps,
            );
            fb = fb.max(
                label_with_model(log, &ob, int8, engine, threads, *lib)?
                    .0
                    .fps,
            );
        }
        line(
            &format!("harl label --engine {engine} (end to end)"),
            fa,
            fb,
        );
        let (same, pixels, flags, n) = compare_labelled(&oa, &ob, &config)?;
        println!(
            "  {engine}: int8 maps agree with float32 on {:.3}% of {pixels} pixels; unsafe flags on {:.2}% of {n} frames",
            100.0 * same as f64 / pixels.max(1) as f64,
            100.0 * flags as f64 / n.max(1) as f64,
        );
    }
    Ok(())
}

//! `geoattn bench`: the pipeline's stages on one cloud, timed per model (part of the binary, not the library).

use std::sync::Arc;
use std::time::{Duration, Instant};

use geoattn::config::BenchArgs;
use geoattn::formats;
use geoattn::geometry::Point;
use geoattn::geometry::knn::{KnnIndex, patch_neighbours};
use geoattn::geometry::merge::{merge_normals, patch_weights};
use geoattn::geometry::patch_features::{FeatureLayout, WIDE_K, local_pca_features};
use geoattn::geometry::tiling::{TilingParams, tile};
use geoattn::metrics::Metrics;
use geoattn::pipeline::{Input, Orient, PCA_MODEL, Pipeline, PredictRequest, RequestOptions, Timings};

use crate::{read_input, start_engine};

/// Random points on the surface of the unit cube: flat faces and sharp edges, the two cases that matter.
fn synthetic_cube(n: usize) -> Vec<Point> {
    let mut s = 0x9E3779B97F4A7C15u64;
    let mut rnd = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 40) as f32 / (1u64 << 24) as f32
    };
    (0..n)
        .map(|_| {
            let face = (rnd() * 6.0) as usize % 6;
            let mut p = [rnd(), rnd(), rnd()];
            p[face / 2] = (face % 2) as f32;
            p
        })
        .collect()
}

pub async fn run(args: BenchArgs) -> Result<(), String> {
    let points: Vec<Point> = match &args.input {
        Some(path) => {
            let (format, bytes) = read_input(path)?;
            formats::decode_points(format, bytes, usize::MAX).map_err(|e| e.to_string())?
        }
        None => synthetic_cube(args.points),
    };
    let models: Vec<String> = args.models.split(',').map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect();
    let orient = Orient::parse(&args.orient).map_err(|e| e.to_string())?;
    let metrics = Metrics::new();
    let engine = start_engine(&args.engine, &metrics, models.iter().any(|m| m != PCA_MODEL)).await?;
    let provider = engine.provider;
    let pipeline = Pipeline::new(Arc::new(engine), args.engine.pipeline_config(), metrics);
    let threads = args.engine.engine_config().threads;
    println!(
        "cloud: {} points ({}); provider {}; {} intra-op threads; {} cores",
        points.len(),
        args.input.as_ref().map_or("synthetic cube surface".to_string(), |p| p.display().to_string()),
        provider.as_str(),
        threads,
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    for p in args.tiling_patch_points.split(',').filter_map(|p| p.trim().parse::<usize>().ok()) {
        let t = Instant::now();
        let index = KnnIndex::new(&points);
        let t_index = t.elapsed();
        let t = Instant::now();
        let tiling = tile(&points, &index, TilingParams::new(p));
        let t_tile = t.elapsed();
        // Merge cost with stand-in votes (every patch says +z).
        let votes: Vec<Vec<Point>> =
            tiling.patches.iter().map(|patch| vec![[0.0, 0.0, 1.0]; patch.indices.len()]).collect();
        let t = Instant::now();
        let weights = patch_weights(&points, &tiling);
        let _ = merge_normals(points.len(), &tiling, &weights, &votes);
        let t_merge = t.elapsed();
        let votes_per_point = (tiling.patches.len() * p) as f64 / points.len() as f64;
        // The `neighbours` input of a graph that takes its xyz kNN from the server (k = 64), one thread.
        let coords: Vec<Vec<f32>> = tiling.patches.iter().map(|patch| patch.gather(&points)).collect();
        let t = Instant::now();
        let rows: Vec<Vec<i64>> = coords.iter().map(|c| patch_neighbours(c, WIDE_K)).collect();
        let t_neighbours = t.elapsed();
        // Then their `features` (local-pca-v1, the multi-scale layout), one thread.
        let t = Instant::now();
        for (c, r) in coords.iter().zip(&rows) {
            std::hint::black_box(local_pca_features(c, r, WIDE_K, FeatureLayout::MultiScale));
        }
        let t_features = t.elapsed();
        let per_patch = |d: Duration| d.as_secs_f64() * 1e3 / tiling.patches.len().max(1) as f64;
        println!(
            "tiling alone at P={p}: kNN index {:.1} ms, cover {:.1} ms -> {} patches ({votes_per_point:.2} votes per point), merge {:.1} ms; per patch: neighbours (k={WIDE_K}) {:.2} ms, local-PCA features {:.2} ms",
            t_index.as_secs_f64() * 1e3,
            t_tile.as_secs_f64() * 1e3,
            tiling.patches.len(),
            t_merge.as_secs_f64() * 1e3,
            per_patch(t_neighbours),
            per_patch(t_features),
        );
    }
    println!(
        "{:<7} {:>8} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10} {:>12}",
        "model",
        "patches",
        "tiling_ms",
        "queue_ms",
        "infer_ms",
        "merge_ms",
        "orient_ms",
        "total_ms",
        "tiling_%",
        "points/s"
    );
    for model in models {
        let mut runs = Vec::new();
        for i in 0..args.repeat.max(2) {
            let request = PredictRequest {
                input: Input::Points { points: points.clone(), decode: Duration::ZERO },
                options: RequestOptions { model: model.clone(), orient, ..Default::default() },
            };
            let t = Instant::now();
            let p = pipeline.predict(request, None).await.map_err(|e| format!("{model}: {e}"))?;
            let wall = t.elapsed();
            if i > 0 {
                runs.push((p.patches, p.timings, wall));
            }
        }
        let n = runs.len() as f64;
        let mean = |f: &dyn Fn(&Timings) -> f64| runs.iter().map(|(_, t, _)| f(t)).sum::<f64>() / n;
        let (tiling, queue, inference, merge, orient_ms, total) = (
            mean(&|t| t.tiling),
            mean(&|t| t.queue),
            mean(&|t| t.inference),
            mean(&|t| t.merge),
            mean(&|t| t.orient),
            mean(&|t| t.total),
        );
        println!(
            "{:<7} {:>8} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>9.1}% {:>12.0}",
            model,
            runs[0].0,
            tiling,
            queue,
            inference,
            merge,
            orient_ms,
            total,
            100.0 * tiling / total.max(1e-9),
            points.len() as f64 / (total / 1e3)
        );
    }
    Ok(())
}

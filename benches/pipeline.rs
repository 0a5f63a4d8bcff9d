//! Time per detection stage at 640×480 (issue: detection pipeline, item 9), on simulator frames.
//!
//! Run with `make bench` (it sets `ORT_DYLIB_PATH`) or `cargo bench --bench pipeline`. One office view is
//! rendered as the live frame (with a small lateral and yaw offset, as a live run has; the pipeline's cost
//! does not depend on what changed) and 21 reference
//! frames at 5 cm spacing around it form the reference sequence (T = 10). Each stage is timed alone, with
//! the inputs the previous stages produce, using the shipped models and both cores:
//! flow (both directions, with the descriptor homography prior) and uncertainty, the forward flow alone
//! (all a detection needs unless it asks for the certainty product), warp, live descriptors, MNN alone
//! (all 21 references in full; the 20 searched in windows, as stage 2 does) and MNN + RANSAC over the 21
//! references, the change detector, post-processing; and the geometry refinement that a site with a camera
//! adds to stage 1 (`vision::calibrated::align`, from the flow's first pass, with the poses given exactly:
//! the pose search costs the same either way).

use changedet::config::Config;
use changedet::domain::StageSwitches;
use changedet::inference::{Models, init_runtime};
use changedet::pipeline::{Settings, Timings, detect, prepare};
use changedet::sim::config::Preset;
use changedet::sim::domains::Site;
use changedet::sim::render::{Lighting, render};
use changedet::sim::runs::PathCurve;
use changedet::sim::{Domain, Pose2};
use changedet::vision::attention::{AttentionParams, Polarity, combine, match_sequence};
use changedet::vision::calibrated::{self, CalibratedParams};
use changedet::vision::flow::{DisFrame, DisParams, dense_flow};
use changedet::vision::mnn::{WindowedSearch, mutual_nearest_neighbours};
use changedet::vision::regions::regions;
use changedet::vision::uncertainty::{UncertaintyParams, align};
use changedet::vision::warp::warp;
use changedet::vision::{GrayImage, RgbImage};
use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use rayon::prelude::*;

fn frame(pose: Pose2, site: &Site) -> RgbImage {
    let cam = Preset::Paper.config().camera();
    let light = Lighting { ambient: [0.3; 3], sun_dir: [0.3, 0.2, 0.93], sun: [0.4; 3], lamp: [0.5; 3], exposure: 1.0 };
    let f = render(&site.scene_with(&site.clutter), &cam, pose, &light, true, None);
    RgbImage::from_rgb8(f.width as usize, f.height as usize, &f.rgb).unwrap()
}

fn bench(c: &mut Criterion) {
    let config = Config::defaults().inference;
    init_runtime(&config).expect("ONNX Runtime: run through `make bench`, which sets ORT_DYLIB_PATH");
    let models = Models::load(&config).unwrap();
    let (descriptor, detector) = (models.descriptor.as_ref().unwrap(), models.detector.as_ref().unwrap());
    let site = Site::generate(Domain::Office, 0);
    let path = PathCurve::new(&site.path);
    let at = path.length() / 2.0;
    let references: Vec<RgbImage> = (-10..=10).map(|k| frame(path.pose(at + 0.05 * f64::from(k)), &site)).collect();
    let mut live_pose = path.pose(at + 0.02);
    live_pose.y += 0.1;
    live_pose.yaw += 0.03;
    let live = frame(live_pose, &site);
    let grids: Vec<_> = references.iter().map(|r| descriptor.describe(r).unwrap()).collect();
    let live_grid = descriptor.describe(&live).unwrap();
    let params = AttentionParams::default();
    let settings = Settings {
        // The shipped model's own scoring: without the certainty product, DIS runs one direction only.
        stages: StageSwitches { warp: true, attention: true, uncertainty: detector.scoring().uncertainty_product },
        polarity: Polarity::Unexplained,
        threshold: 0.5,
        min_region_area: 16,
        matched: 10,
        attention: params,
        views: None,
    };
    let prior = match_sequence(&live_grid, &grids[10..11], 0, &params)[0].as_ref().and_then(|m| m.homography);
    let (live_gray, ref_gray) = (live.to_gray(), references[10].to_gray());
    let alignment =
        align(&live_gray, &ref_gray, prior.as_ref(), &DisParams::default(), &UncertaintyParams::default()).unwrap();
    let prepared =
        prepare(descriptor, None, live.clone(), references[10].clone(), &grids, &settings, &mut Timings::default())
            .unwrap();

    let mut group = c.benchmark_group("pipeline_640x480");
    group.sample_size(10);
    group.bench_function("flow_both_directions_and_uncertainty", |b| {
        b.iter(|| align(&live_gray, &ref_gray, prior.as_ref(), &DisParams::default(), &UncertaintyParams::default()))
    });
    group.bench_function("flow_forward_only", |b| {
        b.iter(|| dense_flow(&live_gray, &ref_gray, prior.as_ref(), &DisParams::default()))
    });
    let camera = Preset::Paper.config().camera().site_camera().for_frames(640, 480);
    let poses = (live_pose.into(), path.pose(at).into());
    // Built in the service's alignment stage, which the geometry's guided passes share.
    let frames = DisFrame::pair(&live_gray, &ref_gray, &DisParams::default());
    group.bench_function("geometry_refinement", |b| {
        b.iter_batched(
            || alignment.clone(),
            |first| {
                let (dis, unc, calibrated) =
                    (DisParams::default(), UncertaintyParams::default(), CalibratedParams::default());
                let with_uncertainty = detector.scoring().uncertainty_product;
                calibrated::align(
                    &camera,
                    (&frames.0, &frames.1),
                    first,
                    poses,
                    &dis,
                    &unc,
                    &calibrated,
                    with_uncertainty,
                )
            },
            BatchSize::LargeInput,
        )
    });
    group.bench_function("warp", |b| b.iter(|| warp(&references[10], &alignment.flow)));
    group.bench_function("live_descriptors", |b| b.iter(|| descriptor.describe(&live).unwrap()));
    group.bench_function("mnn_21_references", |b| {
        b.iter(|| grids.par_iter().map(|g| mutual_nearest_neighbours(&live_grid, g).len()).sum::<usize>())
    });
    // The windowed search's kernel alone: the 20 other references, each in windows around where the
    // matched reference's homography puts the live cells (stage 2 proper chains the homographies).
    let anchor = prior.expect("the bench's matched reference has a homography");
    let expected: Vec<Option<[f64; 2]>> =
        (0..live_grid.len()).map(|i| anchor.apply(live_grid.centre(i)).map(|p| live_grid.grid_position(p))).collect();
    let radius = params.search_radius_cells.expect("the default searches in a window");
    group.bench_function("mnn_windowed_20_references", |b| {
        b.iter(|| {
            let search = WindowedSearch::new(&live_grid);
            let others = grids.iter().enumerate().filter(|&(k, _)| k != 10);
            others.map(|(_, g)| search.matches(g, &expected, radius).len()).sum::<usize>()
        })
    });
    group.bench_function("mnn_ransac_21_references", |b| {
        b.iter(|| {
            let found: Vec<_> = match_sequence(&live_grid, &grids, 10, &params).into_iter().flatten().collect();
            combine(&live_grid, &found, Polarity::Unexplained)
        })
    });
    group.bench_function("change_detector", |b| {
        b.iter(|| detector.predict(&prepared.live, &prepared.warped, &prepared.attention).unwrap())
    });
    let prob = detector.predict(&prepared.live, &prepared.warped, &prepared.attention).unwrap();
    group.bench_function("postprocess", |b| {
        b.iter(|| {
            let prob = changedet::vision::resize::resize_bilinear(&prob, 640, 480);
            let confidence =
                GrayImage::from_fn_par(640, 480, |x, y| prob.get(x, y) * (1.0 - alignment.uncertainty.get(x, y)));
            regions(&confidence, 0.5, 16)
        })
    });
    // The service hands over its decoded frames; the copies made here for each run are not timed.
    group.bench_function("stages_1_to_4", |b| {
        b.iter_batched(
            || (live.clone(), references[10].clone()),
            |(live, reference)| {
                let mut t = Timings::default();
                let p = prepare(descriptor, None, live, reference, &grids, &settings, &mut t).unwrap();
                detect(detector, &p, (640, 480), &settings, &mut t).unwrap()
            },
            BatchSize::LargeInput,
        )
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);

//! Phone queries per second through the gateway's HTTP API with 20 concurrent clients (one
//! device token each; default queue of 8; the per-device rate limit lifted, or the single
//! client would measure the limiter), against one client in the same run (the baseline). Behind the gateway the real optimizer
//! code answers every query on one thread, as the daemon does, against a map built from 36
//! rendered views of the synthetic office; queries are 640×480 PNG images of the office.
//!
//! A query refused with 503 (queue full) or 429 (device over its rate) is retried after the
//! Retry-After the gateway sends, or 20 ms, as a well-behaved phone would; the refusals are
//! counted and printed with the latency percentiles of the served queries.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};

use evsbox_api::multipart::multipart_body;
use evsbox_gateway::api::{router, AppState, Job, Limits};
use evsbox_gateway::tokens::TokenStore;
use evsbox_optimizer::localize::{LayerPoints, LocalizeSettings};
use evsbox_optimizer::{answer, MapView, Method};
use evsbox_sim::venue::ScenePreset;
use evsbox_sim::views::{office_ring, office_ring_pose, phone_like, shoot};
use evsbox_static_map::build::{build, BuildOptions, PosedInput};
use evsbox_static_map::{format, MappedMap};
use evsbox_vision::features::{DescriptorKind, OrbExtractor};

const CLIENTS: usize = 20;
const QUERIES_PER_ROUND: usize = 40;

fn office_layer() -> LayerPoints {
    let camera = phone_like(640, 480);
    let inputs: Vec<PosedInput> = office_ring(camera, 36)
        .into_iter()
        .map(|(name, world_from_camera, rgb)| PosedInput {
            name,
            camera,
            world_from_camera,
            rgb,
        })
        .collect();
    let (map, _) = build(&inputs, &BuildOptions::default(), &mut |_, _, _| {})
        .expect("the office views build into a map");
    let bytes = format::encode(&map).expect("encodes");
    let mapped =
        MappedMap::from_bytes(std::path::Path::new("office.evsmap"), bytes, true).expect("loads");
    LayerPoints::from_static_map(&mapped, &LocalizeSettings::default().retrieval)
        .expect("ORB descriptors")
}

fn png_of(rgb: &[u8], width: u32, height: u32) -> Vec<u8> {
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().expect("PNG header");
    writer.write_image_data(rgb).expect("PNG data");
    writer.finish().expect("PNG end");
    out
}

struct Served {
    latencies: Mutex<Vec<Duration>>,
    refused_busy: AtomicU64,
    refused_rate: AtomicU64,
}

/// Sends `total` queries spread over `clients` threads; returns when all were answered 200.
fn round(
    base: &str,
    tokens: &[String],
    clients: usize,
    total: usize,
    body: &Arc<(String, Vec<u8>)>,
    served: &Arc<Served>,
) {
    let left = Arc::new(AtomicU64::new(total as u64));
    let threads: Vec<_> = tokens[..clients]
        .iter()
        .map(|token| {
            let (base, token, body, served, left) = (
                base.to_string(),
                token.clone(),
                body.clone(),
                served.clone(),
                left.clone(),
            );
            std::thread::spawn(move || {
                let agent: ureq::Agent = ureq::Agent::config_builder()
                    .http_status_as_error(false)
                    .timeout_global(Some(Duration::from_secs(30)))
                    .build()
                    .into();
                while left
                    .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| n.checked_sub(1))
                    .is_ok()
                {
                    let started = Instant::now();
                    loop {
                        let response = agent
                            .post(format!("{base}/v1/localize"))
                            .header("Content-Type", &body.0)
                            .header("Authorization", &format!("Bearer {token}"))
                            .send(&body.1[..])
                            .expect("the gateway answers");
                        let status = response.status().as_u16();
                        if status == 200 {
                            break;
                        }
                        let wait = response
                            .headers()
                            .get("retry-after")
                            .and_then(|v| v.to_str().ok())
                            .and_then(|v| v.parse::<u64>().ok())
                            .map_or(Duration::from_millis(20), Duration::from_secs);
                        match status {
                            503 => served.refused_busy.fetch_add(1, Ordering::Relaxed),
                            429 => served.refused_rate.fetch_add(1, Ordering::Relaxed),
                            other => panic!("unexpected status {other}"),
                        };
                        std::thread::sleep(wait.min(Duration::from_millis(250)));
                    }
                    if let Ok(mut l) = served.latencies.lock() {
                        l.push(started.elapsed());
                    }
                }
            })
        })
        .collect();
    for t in threads {
        t.join().expect("client thread");
    }
}

fn throughput(c: &mut Criterion) {
    let layer = Arc::new(office_layer());
    let camera = phone_like(640, 480);
    let truth = office_ring_pose(0.3, 1.45);
    let image = png_of(&shoot(ScenePreset::Office, camera, truth, 99), 640, 480);
    let request = serde_json::json!({
        "id": "bench",
        "timestamp": 0,
        "camera": {"model": "PINHOLE", "width": 640, "height": 480,
                   "params": [camera.fx, camera.fy, camera.cx, camera.cy]},
    });
    let body = Arc::new(multipart_body(&image, "q.png", &request));

    let dir = tempfile::tempdir().expect("temp dir");
    let tokens_path = dir.path().join("tokens.json");
    let mut store = TokenStore::open(&tokens_path).expect("token store");
    let tokens: Vec<String> = (0..CLIENTS)
        .map(|k| store.issue(&format!("phone-{k}")).expect("token").0)
        .collect();
    let (jobs_in, mut jobs_out) = tokio::sync::mpsc::channel::<Job>(8);
    // The per-device rate (default 4/s) would make the single client measure the limiter;
    // here the optimizer's capacity is what is shared.
    let limits = Limits {
        rate_per_s: 1000.0,
        burst: 1000.0,
        ..Limits::default()
    };
    let state = AppState::new(tokens_path, limits, jobs_in);
    // The optimizer: one thread, the daemon's own answer().
    let worker_layer = layer.clone();
    std::thread::spawn(move || {
        let dynamic = LayerPoints::empty(DescriptorKind::Orb);
        let view = MapView {
            static_layer: Some(&worker_layer),
            dynamic_layer: &dynamic,
            map_version: 1,
        };
        let mut orb = OrbExtractor::new(2000).expect("ORB");
        let settings = LocalizeSettings::default();
        while let Some(job) = jobs_out.blocking_recv() {
            let reply = answer(
                &job.header,
                &job.pixels,
                Some(&view),
                evsbox_optimizer::QueryBackends::features_only(&mut orb),
                Method::Cvpo,
                &settings,
                &Default::default(),
            )
            .reply;
            let _ = job.reply.send(Some(reply));
        }
    });
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    let listener = runtime
        .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .expect("bind");
    let base = format!("http://{}", listener.local_addr().expect("address"));
    runtime.spawn(evsbox_gateway::serve::serve(
        listener,
        router(state),
        evsbox_gateway::serve::ServeSettings::default(),
        Arc::default(),
        None,
    ));

    let mut group = c.benchmark_group(format!("gateway_{QUERIES_PER_ROUND}_queries_640x480"));
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(30));
    for clients in [1, CLIENTS] {
        let served = Arc::new(Served {
            latencies: Mutex::new(Vec::new()),
            refused_busy: AtomicU64::new(0),
            refused_rate: AtomicU64::new(0),
        });
        let name = if clients == 1 {
            "baseline_1_client".to_string()
        } else {
            format!("{clients}_clients")
        };
        group.bench_function(&name, |b| {
            b.iter(|| round(&base, &tokens, clients, QUERIES_PER_ROUND, &body, &served))
        });
        let mut l = served.latencies.lock().expect("latencies").clone();
        l.sort_unstable();
        let at = |q: f64| l[((l.len() - 1) as f64 * q).round() as usize].as_secs_f64() * 1e3;
        eprintln!(
            "{name}: {} queries served, latency p50 {:.0} ms, p99 {:.0} ms; refused on the way: {} busy (503), {} over rate (429)",
            l.len(),
            at(0.5),
            at(0.99),
            served.refused_busy.load(Ordering::Relaxed),
            served.refused_rate.load(Ordering::Relaxed)
        );
    }
    group.finish();
}

criterion_group!(benches, throughput);
criterion_main!(benches);

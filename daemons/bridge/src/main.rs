//! bridge daemon: wires config, the Zenoh session, iceoryx2 and the venue logic.
//!
//! Two directions, two threads. The daemon's loop takes this box's dynamic features from the
//! depth stage (iceoryx2) and puts them on Zenoh, and sends the heartbeats. A receiving
//! thread blocks on the Zenoh subscriber, so that another box's frame reaches the mapserver
//! as soon as it arrives; it owns its own iceoryx2 node and publisher, and hands its counts
//! and errors to the loop, which reports them.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{anyhow, Context};
use evsbox_bridge::venue::Venue;
use evsbox_bridge::wire::{self, FrameHead, Payload};
use evsbox_bridge::{keys, BridgeConfig};
use evsbox_runtime::config::EvsboxConfig;
use evsbox_runtime::prelude::*;
use evsbox_schemas::message_header::wall_clock_ns;
use evsbox_schemas::prelude::*;
use zenoh::Wait;

/// Samples waiting between the Zenoh runtime and the receiving thread: three boxes' second.
const RECEIVE_QUEUE: usize = 256;
/// Errors the receiving thread keeps for the loop to report.
const PENDING_ERRORS: usize = 16;

/// What the receiving thread shares with the loop.
struct Shared {
    venue: Venue,
    frames_in: u64,
    keepalives_in: u64,
    refused_wire: u64,
    refused_clock: u64,
    refused_other: u64,
    mapserver_send_failed: u64,
    errors: Vec<String>,
}

impl Shared {
    fn error(&mut self, message: String) {
        if self.errors.len() < PENDING_ERRORS {
            self.errors.push(message);
        }
    }
}

fn main() -> anyhow::Result<()> {
    let mut daemon = match Daemon::start("bridge", DaemonArgs::from_env(), &[REMOTE_FEATURES]) {
        Err(StartError::ConfigChecked) => return Ok(()),
        other => other?,
    };
    let config: BridgeConfig = daemon.config.section("bridge")?;
    let box_name = config.box_name(&evsbox_runtime::daemon::host_name());
    let mut zenoh_config = zenoh::Config::default();
    for (key, value) in config.zenoh_settings() {
        zenoh_config
            .insert_json5(key, &value)
            .map_err(|e| anyhow!("zenoh setting {key} = {value}: {e}"))?;
    }
    let session = zenoh::open(zenoh_config)
        .wait()
        .map_err(|e| anyhow!("zenoh session ({:?} mode): {e}", config.mode))?;
    let features_out = session
        .declare_publisher(keys::features(&config.venue, &box_name))
        // A slow link loses frames, never stalls the loop: features are fresh or useless.
        .congestion_control(zenoh::qos::CongestionControl::Drop)
        .wait()
        .map_err(|e| anyhow!("zenoh publisher: {e}"))?;
    let heartbeat_out = session
        .declare_publisher(keys::heartbeat(&config.venue, &box_name))
        .wait()
        .map_err(|e| anyhow!("zenoh publisher: {e}"))?;
    let incoming = session
        .declare_subscriber(keys::venue(&config.venue))
        .allowed_origin(zenoh::sample::Locality::Remote)
        .with(zenoh::handlers::FifoChannel::new(RECEIVE_QUEUE))
        .wait()
        .map_err(|e| anyhow!("zenoh subscriber: {e}"))?;
    tracing::info!(
        venue = %config.venue,
        r#box = %box_name,
        zid = %session.zid(),
        mode = ?config.mode,
        connect = ?config.connect,
        "joined the venue"
    );
    let shared = Arc::new(Mutex::new(Shared {
        venue: Venue::new(
            &box_name,
            (config.max_clock_offset_ms * 1e3) as i64,
            config.max_boxes,
        ),
        frames_in: 0,
        keepalives_in: 0,
        refused_wire: 0,
        refused_clock: 0,
        refused_other: 0,
        mapserver_send_failed: 0,
        errors: Vec::new(),
    }));
    let stop = Arc::new(AtomicBool::new(false));
    let receiver = {
        let (shared, stop, evsbox) = (shared.clone(), stop.clone(), daemon.config.clone());
        std::thread::Builder::new()
            .name("bridge-in".into())
            .spawn(move || receive(incoming, &shared, &stop, &evsbox))
            .context("receiving thread")?
    };

    let local: Inbox<DynamicFeature, DynamicFeaturesHeader> =
        Inbox::open(&daemon.node, &DYNAMIC_FEATURES).context("dynamic features subscriber")?;
    let interval = Duration::from_secs_f64(config.heartbeat_interval_s);
    let mut frames_out = 0u64;
    daemon
        .health
        .note(&format!("box {box_name}: no other box heard yet"));
    let stop_reason = daemon.run_with_timers(&[local.listener()], &[interval], |health, event| {
        match event {
            LoopEvent::Input(_) => {
                let mut rejected = Vec::new();
                let drained = local.drain(
                    |header, slice| {
                        let n = (header.count as usize).min(slice.len());
                        let publish_wall_us = header.header.publish_time_ns / 1000;
                        let event_to_wall_us = {
                            let mut shared = shared.lock().expect("bridge state");
                            shared.venue.on_local_frame(header.t_us, publish_wall_us);
                            shared.venue.local_event_to_wall_us().unwrap_or(0)
                        };
                        let head = FrameHead {
                            frame_id: header.frame_id,
                            t_us: header.t_us,
                            event_to_wall_us,
                            descriptor_kind: header.descriptor_kind,
                        };
                        let bytes = wire::encode_features(&box_name, &head, &slice[..n]);
                        let len = bytes.len() as u64;
                        match features_out
                            .put(bytes)
                            .timestamp(session.new_timestamp())
                            .wait()
                        {
                            Ok(()) => {
                                frames_out += 1;
                                health.add_with_rate("feature_frames_out", 1);
                                health.add_with_rate("bytes_out", len);
                            }
                            Err(e) => health.error(format!("zenoh put: {e}")),
                        }
                    },
                    |e| rejected.push(e),
                );
                for e in rejected {
                    health.error(e);
                }
                if let Err(e) = drained {
                    health.error(e);
                }
            }
            LoopEvent::Timer(_) => {
                let event_to_wall_us = shared
                    .lock()
                    .expect("bridge state")
                    .venue
                    .local_event_to_wall_us();
                let beat = wire::Heartbeat {
                    sent_wall_us: wall_clock_ns() / 1000,
                    event_to_wall_us,
                    interval_ms: (config.heartbeat_interval_s * 1e3) as u32,
                    features_out: frames_out,
                };
                let bytes = wire::encode_heartbeat(&box_name, &beat);
                match heartbeat_out
                    .put(bytes)
                    .timestamp(session.new_timestamp())
                    .wait()
                {
                    Ok(()) => health.add("heartbeats_out", 1),
                    Err(e) => health.error(format!("zenoh put: {e}")),
                }
            }
            LoopEvent::Tick => {
                let now = wall_clock_ns() / 1000;
                let mut shared = shared.lock().expect("bridge state");
                for e in std::mem::take(&mut shared.errors) {
                    health.error(e);
                }
                health.set_counter("frames_in", shared.frames_in);
                health.set_counter("keepalives_in", shared.keepalives_in);
                health.set_counter("refused_wire", shared.refused_wire);
                health.set_counter("refused_clock", shared.refused_clock);
                health.set_counter("refused_other", shared.refused_other);
                health.set_counter("mapserver_send_failed", shared.mapserver_send_failed);
                let peers = shared.venue.peers();
                let silent = shared.venue.silent(now);
                health.set_counter("venue_boxes", peers.len() as u64);
                health.set_counter("venue_silent", silent.len() as u64);
                let worst = peers
                    .values()
                    .filter_map(|p| p.wall_offset_us())
                    .map(|o| o.abs())
                    .max()
                    .unwrap_or(0);
                health.gauge("venue_max_clock_offset_ms", worst as f64 / 1e3);
                health.note(&shared.venue.summary(now));
                // A box of the venue that went quiet is the operator's business on every box.
                health.set_state(if silent.is_empty() {
                    DaemonState::Running
                } else {
                    DaemonState::Degraded
                });
            }
        }
    });
    stop.store(true, Ordering::Relaxed);
    let _ = receiver.join();
    let _ = session.close().wait();
    tracing::info!(stop = ?stop_reason?, "bridge stopped");
    Ok(())
}

/// The receiving thread: every sample of the venue's other boxes, checked, converted and
/// handed to this box's mapserver.
fn receive(
    incoming: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    shared: &Mutex<Shared>,
    stop: &AtomicBool,
    evsbox: &EvsboxConfig,
) {
    let opened = evsbox_runtime::ipc::create_node(evsbox, "evsbox-bridge-in")
        .map_err(|e| e.to_string())
        .and_then(|node| {
            Outbox::<DynamicFeature, RemoteFeaturesHeader>::open(&node, &REMOTE_FEATURES)
                .map(|out| (node, out))
                .map_err(|e| e.to_string())
        });
    let (_node, mut to_mapserver) = match opened {
        Ok(opened) => opened,
        Err(e) => {
            tracing::error!(error = %e, "no publisher to the mapserver: nothing is received");
            shared
                .lock()
                .expect("bridge state")
                .error(format!("no publisher to the mapserver: {e}"));
            return;
        }
    };
    while !stop.load(Ordering::Relaxed) {
        let sample = match incoming.recv_timeout(Duration::from_millis(200)) {
            Ok(Some(sample)) => sample,
            Ok(None) => continue,
            Err(e) => {
                shared
                    .lock()
                    .expect("bridge state")
                    .error(format!("zenoh subscriber closed: {e}"));
                return;
            }
        };
        let now = wall_clock_ns() / 1000;
        let bytes = sample.payload().to_bytes();
        let mut state = shared.lock().expect("bridge state");
        let message = match wire::decode(&bytes) {
            Ok(m) => m,
            Err(e) => {
                state.refused_wire += 1;
                state.error(format!("sample on {} refused: {e}", sample.key_expr()));
                continue;
            }
        };
        // The key names the box too: a sample under another box's key is not believed.
        if keys::parse(sample.key_expr().as_str()).map(|(b, _)| b)
            != Some(message.source_box.as_str())
        {
            state.refused_other += 1;
            state.error(format!(
                "sample from box {:?} published under {}",
                message.source_box,
                sample.key_expr()
            ));
            continue;
        }
        // Without the sender's timestamp its clock cannot be checked.
        let Some(sent) = sample
            .timestamp()
            .map(|t| t.get_time().to_duration().as_micros() as u64)
        else {
            state.refused_other += 1;
            state.error(format!("sample on {} has no timestamp", sample.key_expr()));
            continue;
        };
        let mut header = RemoteFeaturesHeader::zeroed();
        header.source_box = FixedStr::new(&message.source_box);
        let features = match &message.payload {
            Payload::Heartbeat(beat) => {
                match state
                    .venue
                    .on_heartbeat(&message.source_box, beat, sent, now)
                {
                    Ok(offset) => {
                        state.keepalives_in += 1;
                        header.clock_offset_us = offset;
                        &[][..]
                    }
                    Err(e) => {
                        state.refused_other += 1;
                        state.error(e.to_string());
                        continue;
                    }
                }
            }
            Payload::Features(frame) => {
                match state
                    .venue
                    .on_features(&message.source_box, frame, sent, now)
                {
                    Ok(accepted) => {
                        state.frames_in += 1;
                        header.frame_id = frame.head.frame_id;
                        header.t_us = accepted.t_us;
                        header.descriptor_kind = frame.head.descriptor_kind;
                        header.count = frame.features.len() as u32;
                        header.clock_offset_us = accepted.clock_offset_us;
                        &frame.features[..]
                    }
                    Err(e) => {
                        if matches!(e, evsbox_bridge::venue::Refusal::ClockOffset { .. }) {
                            state.refused_clock += 1;
                        } else {
                            state.refused_other += 1;
                        }
                        state.error(e.to_string());
                        continue;
                    }
                }
            }
        };
        drop(state);
        if let Err(e) = to_mapserver.send_copy(header, features) {
            let mut state = shared.lock().expect("bridge state");
            state.mapserver_send_failed += 1;
            state.error(format!("to the mapserver: {e}"));
        }
    }
}

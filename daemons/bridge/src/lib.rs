//! Bridge stage (issue #25): carries this box's dynamic features and heartbeats to the
//! venue's other boxes over Zenoh, and theirs to this box's mapserver over iceoryx2. The
//! local data path (capture → … → depth → mapserver) never touches Zenoh: the bridge is one
//! more subscriber of the depth stage's features and one more publisher to the mapserver.
//!
//! Key expressions: `evsbox/<venue>/<box>/features` and `evsbox/<venue>/<box>/heartbeat`;
//! a bridge subscribes to `evsbox/<venue>/*/*`, remote origins only. Tracks are not sent
//! apart: the receiving mapserver derives each remote track's floor path from its features,
//! as it does for its own, so one source of truth crosses the network.
//!
//! Owns: the `[bridge]` section, key expressions, the Zenoh configuration it implies, the
//! wire encoding ([`wire`]) and the venue table ([`venue`]). Never: open a session or a port
//! (`main.rs`), or decide what the mapserver keeps.

pub mod venue;
pub mod wire;

use evsbox_runtime::config::{invalid, ConfigError, Validate};
use serde::Deserialize;

/// How this box's Zenoh session joins the venue.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Talks directly to the other boxes (found by scouting or `connect`).
    Peer,
    /// Talks only through the routers in `connect` (a large venue, see the README).
    Client,
}

/// `[bridge]` section.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeConfig {
    /// The venue's name: boxes of one venue share it (a Zenoh key chunk).
    pub venue: String,
    /// This box's name in the venue; "" = the host name.
    #[serde(rename = "box")]
    pub box_name: String,
    /// `peer` or `client`.
    pub mode: Mode,
    /// Zenoh endpoints to connect to (`tcp/10.0.0.12:7447`): other boxes, or routers.
    pub connect: Vec<String>,
    /// Zenoh endpoints to listen on; [] = Zenoh's default for the mode.
    pub listen: Vec<String>,
    /// Find the other boxes by Zenoh's multicast scouting on the LAN.
    pub scouting: bool,
    /// A box whose wall clock is further than this from ours has its features refused, ms.
    pub max_clock_offset_ms: f64,
    /// Seconds between this bridge's heartbeats (a box not heard for three is silent).
    pub heartbeat_interval_s: f64,
    /// Most other boxes taken into the venue table.
    pub max_boxes: usize,
}

impl Validate for BridgeConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        const NAME: &str = "1–32 of [A-Za-z0-9_-]";
        if !wire::valid_name(&self.venue) {
            return Err(invalid("bridge.venue", format!("{:?}", self.venue), NAME));
        }
        if !self.box_name.is_empty() && !wire::valid_name(&self.box_name) {
            return Err(invalid(
                "bridge.box",
                format!("{:?}", self.box_name),
                &format!("\"\" (the host name) or {NAME}"),
            ));
        }
        for (key, endpoints) in [
            ("bridge.connect", &self.connect),
            ("bridge.listen", &self.listen),
        ] {
            if let Some(bad) = endpoints.iter().find(|e| !valid_endpoint(e)) {
                return Err(invalid(
                    key,
                    format!("{bad:?}"),
                    "Zenoh endpoints such as \"tcp/10.0.0.12:7447\" or \"udp/[fe80::1]:7447\"",
                ));
            }
        }
        if self.mode == Mode::Client && self.connect.is_empty() {
            return Err(invalid(
                "bridge.connect",
                "[]",
                "at least one router's endpoint when mode = \"client\"",
            ));
        }
        if !(self.max_clock_offset_ms.is_finite() && self.max_clock_offset_ms > 0.0) {
            return Err(invalid(
                "bridge.max_clock_offset_ms",
                self.max_clock_offset_ms,
                "> 0",
            ));
        }
        if !(self.heartbeat_interval_s.is_finite()
            && (0.05..=60.0).contains(&self.heartbeat_interval_s))
        {
            return Err(invalid(
                "bridge.heartbeat_interval_s",
                self.heartbeat_interval_s,
                "0.05–60",
            ));
        }
        if self.max_boxes == 0 || self.max_boxes > 255 {
            return Err(invalid("bridge.max_boxes", self.max_boxes, "1–255"));
        }
        Ok(())
    }
}

/// `proto/address:port`, with a protocol this build carries.
fn valid_endpoint(endpoint: &str) -> bool {
    let Some((proto, address)) = endpoint.split_once('/') else {
        return false;
    };
    matches!(proto, "tcp" | "udp")
        && address
            .rsplit_once(':')
            .is_some_and(|(host, port)| !host.is_empty() && port.parse::<u16>().is_ok())
}

impl BridgeConfig {
    /// This box's name: the configured one, else the host name made into a key chunk.
    pub fn box_name(&self, host_name: &str) -> String {
        if !self.box_name.is_empty() {
            return self.box_name.clone();
        }
        let name: String = host_name
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                    c
                } else {
                    '-'
                }
            })
            .take(wire::MAX_NAME)
            .collect();
        if name.is_empty() {
            "evsbox".into()
        } else {
            name
        }
    }

    /// The Zenoh configuration this section means, as JSON5 key/value pairs for
    /// `zenoh::Config::insert_json5` (kept as text so that this crate's logic and tests need
    /// no session).
    pub fn zenoh_settings(&self) -> Vec<(&'static str, String)> {
        let list = |v: &[String]| serde_json::to_string(v).expect("a list of strings is JSON");
        let mut out = vec![
            (
                "mode",
                match self.mode {
                    Mode::Peer => "\"peer\"".to_string(),
                    Mode::Client => "\"client\"".to_string(),
                },
            ),
            ("connect/endpoints", list(&self.connect)),
            ("scouting/multicast/enabled", self.scouting.to_string()),
            // Physical clocks on the samples: see `venue`.
            ("timestamping/enabled", "false".to_string()),
        ];
        if !self.listen.is_empty() {
            out.push(("listen/endpoints", list(&self.listen)));
        }
        out
    }
}

/// Key expressions of the venue.
pub mod keys {
    /// Where box `box_name` of `venue` publishes its dynamic features.
    pub fn features(venue: &str, box_name: &str) -> String {
        format!("evsbox/{venue}/{box_name}/features")
    }
    /// Where it publishes its heartbeats.
    pub fn heartbeat(venue: &str, box_name: &str) -> String {
        format!("evsbox/{venue}/{box_name}/heartbeat")
    }
    /// Everything every box of `venue` publishes.
    pub fn venue(venue: &str) -> String {
        format!("evsbox/{venue}/*/*")
    }
    /// The box a key belongs to and what it carries (`features`, `heartbeat`).
    pub fn parse(key: &str) -> Option<(&str, &str)> {
        let mut parts = key.split('/');
        match (
            parts.next(),
            parts.next(),
            parts.next(),
            parts.next(),
            parts.next(),
        ) {
            (Some("evsbox"), Some(_venue), Some(box_name), Some(topic), None) => {
                Some((box_name, topic))
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_runtime::config::EvsboxConfig;

    fn defaults() -> BridgeConfig {
        EvsboxConfig::defaults().unwrap().section("bridge").unwrap()
    }

    #[test]
    fn defaults_are_a_peer_that_scouts() {
        let c = defaults();
        assert_eq!((c.mode, c.scouting), (Mode::Peer, true));
        assert_eq!(c.box_name("nuc 7.lan"), "nuc-7-lan");
        let settings = c.zenoh_settings();
        assert!(settings.contains(&("mode", "\"peer\"".into())));
        assert!(settings.contains(&("scouting/multicast/enabled", "true".into())));
    }

    #[test]
    fn bad_sections_are_refused_by_key() {
        let refused = |edit: &dyn Fn(&mut BridgeConfig)| {
            let mut c = defaults();
            edit(&mut c);
            match c.validate() {
                Err(ConfigError::Invalid { key, .. }) => key,
                other => panic!("accepted: {other:?}"),
            }
        };
        assert_eq!(refused(&|c| c.venue = "a/b".into()), "bridge.venue");
        assert_eq!(refused(&|c| c.box_name = "*".into()), "bridge.box");
        assert_eq!(
            refused(&|c| c.connect = vec!["10.0.0.1:7447".into()]),
            "bridge.connect"
        );
        assert_eq!(
            refused(&|c| c.listen = vec!["quic/1.2.3.4:7447".into()]),
            "bridge.listen"
        );
        assert_eq!(refused(&|c| c.mode = Mode::Client), "bridge.connect");
        assert_eq!(
            refused(&|c| c.max_clock_offset_ms = f64::NAN),
            "bridge.max_clock_offset_ms"
        );
        let mut ok = defaults();
        ok.connect = vec!["tcp/127.0.0.1:7447".into(), "udp/[::1]:7448".into()];
        ok.validate().unwrap();
    }

    #[test]
    fn keys_name_the_box() {
        assert_eq!(keys::features("mall", "b3"), "evsbox/mall/b3/features");
        assert_eq!(
            keys::parse("evsbox/mall/b3/heartbeat"),
            Some(("b3", "heartbeat"))
        );
        assert_eq!(keys::parse("evsbox/mall/b3"), None);
        assert_eq!(keys::parse("other/mall/b3/features"), None);
    }
}

//! `evsbox events` against files written through the library: exact stats keys and counts,
//! CSV rows in stream order, conversions that keep every event, a rendered image.

use std::path::Path;
use std::process::Command;

use evsbox_evt::codec::{CdEvent, Event, EventFormat, Polarity, TriggerEdge, TriggerEvent};
use evsbox_evt::raw_file::write_events;

fn evsbox(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_evsbox"))
        .args(args)
        .env_remove("EVSBOX_CONFIG")
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn sample_events() -> Vec<Event> {
    let mut events = Vec::new();
    for k in 0..500u64 {
        let t = 1000 + k * 250;
        if k % 50 == 0 {
            events.push(Event::Trigger(TriggerEvent {
                t_us: t,
                channel: 0,
                edge: TriggerEdge::Rising,
            }));
        }
        for i in 0..(k % 6) {
            events.push(Event::Cd(CdEvent {
                t_us: t,
                x: ((k * 7 + i * 3) % 1280) as u16,
                y: (k % 720) as u16,
                polarity: if k % 3 == 0 {
                    Polarity::On
                } else {
                    Polarity::Off
                },
            }));
        }
        if k % 50 == 25 {
            events.push(Event::Trigger(TriggerEvent {
                t_us: t,
                channel: 0,
                edge: TriggerEdge::Falling,
            }));
        }
    }
    events
}

fn write_raw(path: &Path, format: EventFormat, events: &[Event]) {
    write_events(path, format, 1280, 720, events).unwrap();
}

#[test]
fn stats_json_has_exactly_the_contract_keys() {
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("a.raw");
    let events = sample_events();
    write_raw(&raw, EventFormat::Evt3, &events);
    let (ok, out, err) = evsbox(&["events", "stats", raw.to_str().unwrap(), "--json"]);
    assert!(ok, "{err}");
    let json: serde_json::Value = serde_json::from_str(&out).unwrap();
    let mut keys: Vec<&str> = json
        .as_object()
        .unwrap()
        .keys()
        .map(|k| k.as_str())
        .collect();
    keys.sort();
    assert_eq!(
        keys,
        [
            "cd_events",
            "cd_off",
            "cd_on",
            "decode_errors",
            "erc_in_count",
            "erc_out_count",
            "ext_triggers_falling",
            "ext_triggers_rising",
            "first_t_us",
            "format",
            "height",
            "last_t_us",
            "monitoring_words",
            "width"
        ]
    );
    let cd: Vec<&CdEvent> = events
        .iter()
        .filter_map(|e| match e {
            Event::Cd(c) => Some(c),
            _ => None,
        })
        .collect();
    let on = cd.iter().filter(|c| c.polarity == Polarity::On).count() as u64;
    assert_eq!(json["format"], "evt3");
    assert_eq!(json["width"], 1280);
    assert_eq!(json["cd_events"], cd.len() as u64);
    assert_eq!(json["cd_on"], on);
    assert_eq!(json["cd_off"], cd.len() as u64 - on);
    assert_eq!(json["ext_triggers_rising"], 10);
    assert_eq!(json["ext_triggers_falling"], 10);
    assert_eq!(json["first_t_us"], 1000);
    assert_eq!(json["last_t_us"], 1000 + 499 * 250);
    assert_eq!(json["decode_errors"], 0);
}

#[test]
fn export_and_conversions_keep_every_event() {
    let dir = tempfile::tempdir().unwrap();
    let events = sample_events();
    let original = dir.path().join("orig.raw");
    write_raw(&original, EventFormat::Evt3, &events);
    let export = |file: &Path, tag: &str| -> (String, String) {
        let cd = dir.path().join(format!("{tag}-cd.csv"));
        let tr = dir.path().join(format!("{tag}-tr.csv"));
        let (ok, _, err) = evsbox(&[
            "events",
            "export",
            file.to_str().unwrap(),
            "--cd",
            cd.to_str().unwrap(),
            "--triggers",
            tr.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
        (
            std::fs::read_to_string(cd).unwrap(),
            std::fs::read_to_string(tr).unwrap(),
        )
    };
    let (cd_csv, tr_csv) = export(&original, "orig");
    assert!(cd_csv.starts_with("t,x,y,p\n"));
    assert!(tr_csv.starts_with("t,id,edge\n1000,0,1\n"));
    let rows = cd_csv.lines().count() - 1;
    assert_eq!(
        rows,
        events.iter().filter(|e| matches!(e, Event::Cd(_))).count()
    );

    // a row of the expected set, checked exactly: k = 1 has one event at x = 7, y = 1, OFF
    assert!(cd_csv.contains("\n1250,7,1,0\n"), "{}", &cd_csv[..200]);

    let mut previous = original.clone();
    for (i, format) in ["evt2", "evt21", "evt21-little", "evt3"].iter().enumerate() {
        let next = dir.path().join(format!("conv{i}.raw"));
        let (ok, _, err) = evsbox(&[
            "events",
            "convert",
            previous.to_str().unwrap(),
            next.to_str().unwrap(),
            "--format",
            format,
        ]);
        assert!(ok, "{format}: {err}");
        let (cd2, tr2) = export(&next, &format!("c{i}"));
        let mut a: Vec<&str> = cd_csv.lines().collect();
        let mut b: Vec<&str> = cd2.lines().collect();
        a.sort();
        b.sort();
        assert_eq!(a, b, "CD events differ after conversion to {format}");
        assert_eq!(tr_csv, tr2, "triggers differ after conversion to {format}");
        previous = next;
    }
    let header = std::fs::read(dir.path().join("conv1.raw")).unwrap();
    let text = String::from_utf8_lossy(&header[..200]);
    assert!(
        text.contains("% format EVT21;height=720;width=1280;endianness=legacy"),
        "{text}"
    );
}

#[test]
fn render_writes_an_image_of_the_sensor_size() {
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("r.raw");
    write_raw(&raw, EventFormat::Evt2, &sample_events());
    let png = dir.path().join("f.png");
    let (ok, out, err) = evsbox(&[
        "events",
        "render",
        raw.to_str().unwrap(),
        "--at",
        "1000",
        "--window-us",
        "5000",
        "-o",
        png.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    // k = 0..19 lie in [1000, 6000): Σ k%6 over k < 20 = 3·15 + (0+1) = 46
    assert!(out.starts_with("46 events"), "{out}");
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&png).unwrap()));
    let reader = decoder.read_info().unwrap();
    assert_eq!((reader.info().width, reader.info().height), (1280, 720));
}

#[test]
fn bad_inputs_get_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.raw");
    std::fs::write(&junk, b"not an event file").unwrap();
    let (ok, _, err) = evsbox(&["events", "stats", junk.to_str().unwrap()]);
    assert!(!ok);
    assert!(err.contains("names no event format"), "{err}");
    let (ok, _, err) = evsbox(&["events", "stats", "/nonexistent.raw"]);
    assert!(!ok);
    assert!(err.contains("/nonexistent.raw"), "{err}");
    let raw = dir.path().join("ok.raw");
    write_raw(&raw, EventFormat::Evt3, &sample_events());
    let (ok, _, err) = evsbox(&[
        "events",
        "convert",
        raw.to_str().unwrap(),
        "/tmp/x.raw",
        "--format",
        "evt4",
    ]);
    assert!(!ok);
    assert!(err.contains("invalid value 'evt4'"), "{err}");
    assert!(
        err.contains("evt21-little"),
        "the formats are listed: {err}"
    );
}

/// `events stats` decodes EVT 3.0 in parts side by side; whatever the number of parts and
/// rounds, it must count what one decoder counts, on a real camera's word mix with damage in
/// the middle and a truncated last word.
#[test]
fn evt3_counted_in_parts_equals_one_decoder() {
    use evsbox_cli::events::count_evt3_in_parts;
    use evsbox_evt::codec::evt3::Evt3Decoder;
    use evsbox_evt::codec::CountingSink;
    use evsbox_evt::raw_file::{RawHeader, RawWriter};

    let mut payload = Vec::new();
    evsbox_evt::synthetic::imx636_sparse_evt3(1280, 720, 113_000.0, 24.0, 9, &mut payload);
    for (k, at) in [0.31, 0.52, 0.77].into_iter().enumerate() {
        // A burst of noise: stray words of every type, rows beyond the sensor, a cut group.
        let at = (payload.len() as f64 * at) as usize & !1;
        for (j, byte) in payload[at..at + 64].iter_mut().enumerate() {
            *byte = (j as u8).wrapping_mul(37).wrapping_add(k as u8 * 101);
        }
    }
    payload.push(0x42);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sparse.raw");
    let mut writer =
        RawWriter::create(&path, &RawHeader::new(EventFormat::Evt3, 1280, 720)).unwrap();
    writer.write_payload(&payload).unwrap();
    writer.finish().unwrap();

    let mut one = Evt3Decoder::new(1280, 720);
    let mut expected = CountingSink::default();
    one.decode(&payload, &mut expected);
    one.finish();
    assert!(
        one.stats().errors() > 3,
        "the damage shows: {:?}",
        one.stats()
    );
    assert_eq!(one.stats().truncated_bytes, 1);
    let len = payload.len() as u64;
    for parts in [1, 2, 3, 5] {
        for round in [3 << 20, 64 << 20] {
            let mut last_progress = 0;
            let (counts, stats) =
                count_evt3_in_parts(&path, len, (1280, 720), parts, round, |done, total| {
                    assert!(done > last_progress && done <= total);
                    last_progress = done;
                })
                .unwrap();
            assert_eq!(last_progress, len);
            assert_eq!(counts, expected, "{parts} parts, rounds of {round}");
            assert_eq!(&stats, one.stats(), "{parts} parts, rounds of {round}");
        }
    }
}

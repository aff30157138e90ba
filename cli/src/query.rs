//! `evsbox query --url URL --token T --image IMG --camera MODEL:w,h,p1,p2,…` — a phone-like
//! client of the gateway: one multipart `POST /v1/localize`, the answer printed. Over
//! `https://` the box's certificate is verified against its CA (`--ca`) or a pinned
//! fingerprint (`--pin`), as a phone app does; `http://` is for a loopback gateway.
//!
//! Owns: building the request. Never: localization.

use std::path::Path;

use anyhow::{bail, Context};

/// A parsed `--camera` argument.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraArg {
    /// COLMAP model name.
    pub model: String,
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// Parameters.
    pub params: Vec<f64>,
}

impl From<&evsbox_dataset::layout::ColmapCamera> for CameraArg {
    /// A dataset's camera JSON (its model name in any case).
    fn from(camera: &evsbox_dataset::layout::ColmapCamera) -> Self {
        Self {
            model: camera.model.to_uppercase(),
            width: camera.width,
            height: camera.height,
            params: camera.params.clone(),
        }
    }
}

/// Parses `MODEL:w,h,p1,p2,…` (e.g. `PINHOLE:640,480,500,500,320,240`).
pub fn parse_camera(text: &str) -> anyhow::Result<CameraArg> {
    let (model, rest) = text
        .split_once(':')
        .context("--camera is MODEL:width,height,params… (e.g. PINHOLE:640,480,500,500,320,240)")?;
    let values: Vec<f64> = rest
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .context("--camera values must be numbers")?;
    if values.len() < 3
        || values[0] < 1.0
        || values[1] < 1.0
        || values[0].fract() != 0.0
        || values[1].fract() != 0.0
    {
        bail!("--camera needs width, height (whole pixels) and the model's parameters");
    }
    Ok(CameraArg {
        model: model.to_uppercase(),
        width: values[0] as u32,
        height: values[1] as u32,
        params: values[2..].to_vec(),
    })
}

/// Parses `--prior X,Y,Z,QW,QX,QY,QZ[,SIGMA_M,SIGMA_DEG]` (camera-to-world in the map frame,
/// the phone's own estimate) into the request's `prior` object, checked as the gateway checks
/// it.
pub fn parse_prior(text: &str) -> anyhow::Result<serde_json::Value> {
    let values: Vec<f64> = text
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .context("--prior values must be numbers")?;
    if !(values.len() == 7 || values.len() == 9) {
        bail!("--prior is X,Y,Z,QW,QX,QY,QZ with an optional SIGMA_M,SIGMA_DEG (9 or 7 numbers)");
    }
    let prior = evsbox_api::PriorJson {
        position: [values[0], values[1], values[2]],
        orientation: [values[3], values[4], values[5], values[6]],
        position_sigma_m: values.get(7).copied(),
        orientation_sigma_deg: values.get(8).copied(),
    };
    prior.check().map_err(|why| anyhow::anyhow!("--{why}"))?;
    Ok(serde_json::to_value(prior)?)
}

/// Reads `--motion FILE.csv`: the phone's recent VIO trajectory, one sample a row under the
/// header `t_us,x,y,z,qw,qx,qy,qz` (box-clock µs; camera position and orientation in the
/// phone's odometry frame, y up as ARKit and ARCore give it), checked as the gateway checks it.
pub fn read_motion_csv(path: &Path) -> anyhow::Result<serde_json::Value> {
    Ok(serde_json::to_value(read_motion_samples(path)?)?)
}

/// The samples of a motion CSV (see [`read_motion_csv`]), checked as the gateway checks them.
pub fn read_motion_samples(path: &Path) -> anyhow::Result<Vec<evsbox_api::MotionSampleJson>> {
    #[derive(serde::Deserialize)]
    struct Row {
        t_us: u64,
        x: f64,
        y: f64,
        z: f64,
        qw: f64,
        qx: f64,
        qy: f64,
        qz: f64,
    }
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .with_context(|| format!("reading {}", path.display()))?;
    let mut motion = Vec::new();
    let mut rows = 0;
    for (line, row) in reader.deserialize::<Row>().enumerate() {
        rows += 1;
        // Past the API's limit only the count matters (the check below names it).
        if motion.len() == evsbox_api::request::MAX_MOTION_SAMPLES {
            continue;
        }
        let r = row.with_context(|| {
            format!(
                "{} row {}: expected t_us,x,y,z,qw,qx,qy,qz",
                path.display(),
                line + 1
            )
        })?;
        motion.push(evsbox_api::MotionSampleJson {
            t_us: r.t_us,
            position: [r.x, r.y, r.z],
            orientation: [r.qw, r.qx, r.qy, r.qz],
        });
    }
    if rows > motion.len() {
        bail!(
            "{}: {rows} samples; the phone API takes at most {} (10 s at 20 Hz)",
            path.display(),
            evsbox_api::request::MAX_MOTION_SAMPLES
        );
    }
    evsbox_api::request::check_motion(&motion)
        .map_err(|why| anyhow::anyhow!("{}: {why}", path.display()))?;
    Ok(motion)
}

use evsbox_api::multipart::multipart_body;

/// Where a query goes, and as whom.
#[derive(Debug, Clone, Copy)]
pub struct Gateway<'a> {
    /// `https://box:8870` (or `http://` on loopback).
    pub url: &'a str,
    /// How the box's certificate is trusted (https only).
    pub trust: Option<&'a evsbox_tls::client::Trust>,
    /// The device token.
    pub token: &'a str,
}

/// Sends one query; returns the HTTP status and the JSON answer.
pub fn query(
    gateway: &Gateway<'_>,
    image: &Path,
    camera: &CameraArg,
    timestamp: u64,
    method: Option<&str>,
    prior: Option<&serde_json::Value>,
    motion: Option<&serde_json::Value>,
) -> anyhow::Result<(u16, serde_json::Value)> {
    let Gateway { url, trust, token } = *gateway;
    let bytes = std::fs::read(image).with_context(|| format!("reading {}", image.display()))?;
    let mut request = serde_json::json!({
        "id": image.file_name().and_then(|n| n.to_str()).unwrap_or("query"),
        "timestamp": timestamp,
        "camera": {"model": camera.model, "width": camera.width, "height": camera.height, "params": camera.params},
    });
    if let Some(m) = method {
        request["method"] = serde_json::json!(m);
    }
    if let Some(p) = prior {
        request["prior"] = p.clone();
    }
    if let Some(m) = motion {
        request["motion"] = m.clone();
    }
    let (content_type, body) = multipart_body(&bytes, "query", &request);
    if url.starts_with("https://") {
        let trust = trust.context(
            "an https:// gateway needs --ca FILE (the box's ca.pem) or --pin FINGERPRINT (`evsbox tls show` on the box)",
        )?;
        let (status, text) = post_tls(url, trust, token, &content_type, body)?;
        let json = serde_json::from_str(&text).unwrap_or(serde_json::json!({"raw": text}));
        return Ok((status, json));
    }
    if trust.is_some() {
        bail!("--ca and --pin are for an https:// gateway");
    }
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(std::time::Duration::from_secs(30)))
        .build()
        .into();
    let endpoint = format!("{}/v1/localize", url.trim_end_matches('/'));
    let mut response = agent
        .post(&endpoint)
        .header("Authorization", &format!("Bearer {token}"))
        .header("Content-Type", &content_type)
        .send(&body[..])
        .with_context(|| format!("POST {endpoint}"))?;
    let status = response.status().as_u16();
    let text = response
        .body_mut()
        .read_to_string()
        .context("reading the answer")?;
    let json = serde_json::from_str(&text).unwrap_or(serde_json::json!({"raw": text}));
    Ok((status, json))
}

/// `POST /v1/localize` over TLS, trusting `trust`: a rustls handshake (the box certificate
/// verified as configured) and one HTTP/1.1 request by hyper. Returns the status and body.
fn post_tls(
    url: &str,
    trust: &evsbox_tls::client::Trust,
    token: &str,
    content_type: &str,
    body: Vec<u8>,
) -> anyhow::Result<(u16, String)> {
    use http_body_util::BodyExt;
    let uri: hyper::Uri = format!("{}/v1/localize", url.trim_end_matches('/'))
        .parse()
        .with_context(|| format!("--url {url} is not a URL"))?;
    let host = uri
        .host()
        .context("--url has no host")?
        .trim_matches(['[', ']'])
        .to_string();
    let port = uri.port_u16().unwrap_or(443);
    let config = evsbox_tls::client::client_config(trust)?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the client runtime")?;
    runtime.block_on(async move {
        let patience = std::time::Duration::from_secs(30);
        let tcp = tokio::time::timeout(patience, tokio::net::TcpStream::connect((host.as_str(), port)))
            .await
            .with_context(|| format!("connecting to {host}:{port}: no answer in 30 s"))?
            .with_context(|| format!("connecting to {host}:{port}"))?;
        let name = rustls_pki_types::ServerName::try_from(host.clone())
            .with_context(|| format!("{host} is not a host name or address"))?;
        let tls = tokio_rustls::TlsConnector::from(std::sync::Arc::new(config))
            .connect(name, tcp)
            .await
            .with_context(|| format!("TLS with {host}:{port} (is it the box, and is its certificate the one trusted?)"))?;
        // RFC 9110 §7.2: an IPv6 literal goes in brackets.
        let authority = if host.contains(':') {
            format!("[{host}]:{port}")
        } else {
            format!("{host}:{port}")
        };
        let (mut sender, connection) =
            hyper::client::conn::http1::handshake(hyper_util::rt::TokioIo::new(tls)).await?;
        tokio::spawn(connection);
        let request = hyper::Request::post(uri.path())
            .header(hyper::header::HOST, authority)
            .header(hyper::header::AUTHORIZATION, format!("Bearer {token}"))
            .header(hyper::header::CONTENT_TYPE, content_type)
            .body(http_body_util::Full::new(hyper::body::Bytes::from(body)))?;
        let response = tokio::time::timeout(patience, sender.send_request(request))
            .await
            .context("no answer in 30 s")??;
        let status = response.status().as_u16();
        let bytes = response.into_body().collect().await?.to_bytes();
        Ok((status, String::from_utf8_lossy(&bytes).into_owned()))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_arguments_parse_or_say_why() {
        let c = parse_camera("pinhole:640,480,500,500,320,240").unwrap();
        assert_eq!((c.model.as_str(), c.width, c.height), ("PINHOLE", 640, 480));
        assert_eq!(c.params, vec![500.0, 500.0, 320.0, 240.0]);
        assert!(parse_camera("PINHOLE").is_err());
        assert!(parse_camera("PINHOLE:640.5,480,1").is_err());
        assert!(parse_camera("PINHOLE:a,b").is_err());
    }

    #[test]
    fn a_motion_csv_becomes_the_request_array_or_says_which_row_is_wrong() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("vio.csv");
        std::fs::write(
            &path,
            "t_us,x,y,z,qw,qx,qy,qz\n1000, 0.0, 1.4, 0.0, 1, 0, 0, 0\n51000,0.05,1.4,-0.02,1,0,0,0\n",
        )
        .unwrap();
        let motion = read_motion_csv(&path).unwrap();
        assert_eq!(motion.as_array().unwrap().len(), 2);
        assert_eq!(motion[1]["t_us"], 51000);
        assert_eq!(motion[1]["position"][2], -0.02);
        std::fs::write(
            &path,
            "t_us,x,y,z,qw,qx,qy,qz\n1000,0,1.4,0,1,0,0,0\n500,0,1.4,0,1,0,0,0\n",
        )
        .unwrap();
        let e = read_motion_csv(&path).unwrap_err().to_string();
        assert!(e.contains("motion[1].t_us"), "{e}");
        std::fs::write(&path, "t_us,x,y,z,qw,qx,qy,qz\n1000,0,one,0,1,0,0,0\n").unwrap();
        let e = format!("{:#}", read_motion_csv(&path).unwrap_err());
        assert!(e.contains("row 1"), "{e}");
        assert!(read_motion_csv(&dir.path().join("missing.csv")).is_err());
        let long: String = (0..250)
            .map(|i| format!("{},0,1.4,0,1,0,0,0\n", 1000 + i * 20_000))
            .collect();
        std::fs::write(&path, format!("t_us,x,y,z,qw,qx,qy,qz\n{long}")).unwrap();
        let e = read_motion_csv(&path).unwrap_err().to_string();
        assert!(e.contains("250 samples"), "{e}");
    }

    #[test]
    fn prior_arguments_become_the_request_object_or_say_why() {
        let p = parse_prior("1,2,1.5,1,0,0,0,0.3,3").unwrap();
        assert_eq!(p["position"], serde_json::json!([1.0, 2.0, 1.5]));
        assert_eq!(p["orientation"], serde_json::json!([1.0, 0.0, 0.0, 0.0]));
        assert_eq!(p["position_sigma_m"], serde_json::json!(0.3));
        assert_eq!(p["orientation_sigma_deg"], serde_json::json!(3.0));
        let bare = parse_prior("1,2,1.5,0,0,0,1").unwrap();
        assert!(bare.get("position_sigma_m").is_none());
        for bad in [
            "1,2,3",
            "1,2,3,0,0,0,0",
            "1,2,3,1,0,0,0,0.3",
            "1,2,3,1,0,0,0,0,3",
            "a,2,3,1,0,0,0",
        ] {
            assert!(parse_prior(bad).is_err(), "{bad}");
        }
    }
}

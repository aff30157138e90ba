//! The phones' HTTP API (design.md §5): `POST /v1/localize` (multipart: `image` JPEG/PNG +
//! `request` JSON), `GET /v1/stream` (WebSocket, continuous queries), `GET /v1/health`,
//! `GET /v1/map`. Every failure is a JSON error with its
//! HTTP status — 400 malformed, 401 no or bad token (with `WWW-Authenticate`), 405 a method
//! the endpoint does not take, 413 too large, 415 not JPEG/PNG, 422 not localized, 429 over the
//! device's rate, 503 optimizer busy or down — and never takes the server down. Queries go to the optimizer through a bounded queue (`Job`), so a flood waits
//! in no one's way: beyond the queue the answer is 503 at once.
//!
//! Owns: HTTP, authentication, limits, the JSON shapes. Never: IPC (the bridge in `main.rs`).

use std::num::NonZeroU32;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::{DefaultBodyLimit, Multipart, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use tokio::sync::{mpsc, oneshot};

use evsbox_schemas::gateway_to_optimizer::{
    LocalizeReply, LocalizeRequestHeader, LocalizeStatus, MethodId, MAX_QUERY_PIXELS,
};

use evsbox_api::answer::{
    AccuracyJson, ErrorAnswer, ErrorBody, Health, HolderJson, InliersJson, LocalizeAnswer, MapInfo,
    PoseJson, StreamErrorAnswer, TimingsJson,
};
use evsbox_api::request::LocalizeRequest;
use evsbox_api::tokens::TokenCache;

use crate::operator::{QueryRecord, RecentQueries};

/// One query for the optimizer, answered on `reply`.
pub struct Job {
    /// The request header.
    pub header: LocalizeRequestHeader,
    /// Gray pixels, width × height.
    pub pixels: Vec<u8>,
    /// Where the answer goes (None: the optimizer did not answer).
    pub reply: oneshot::Sender<Option<LocalizeReply>>,
}

/// Limits (`[gateway]` keys).
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Largest request body, bytes.
    pub max_body_bytes: usize,
    /// Largest image, pixels.
    pub max_image_pixels: usize,
    /// Sustained queries per second per device.
    pub rate_per_s: f64,
    /// Queries a device may send at once above the rate.
    pub burst: f64,
    /// Longest wait for the optimizer.
    pub optimizer_timeout: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_body_bytes: 16 << 20,
            max_image_pixels: MAX_QUERY_PIXELS,
            rate_per_s: 4.0,
            burst: 8.0,
            optimizer_timeout: Duration::from_secs(5),
        }
    }
}

/// The per-device token buckets: governor's GCRA, keyed by device name. Devices are those
/// holding a token, so the map stays as small as the token file.
type DeviceLimiter = governor::DefaultKeyedRateLimiter<String>;

fn device_limiter(limits: &Limits) -> DeviceLimiter {
    let period = Duration::from_secs_f64(1.0 / limits.rate_per_s.max(1e-3));
    let burst = NonZeroU32::new(limits.burst.max(1.0) as u32).unwrap_or(NonZeroU32::MIN);
    let quota = governor::Quota::with_period(period)
        .unwrap_or_else(|| governor::Quota::per_second(NonZeroU32::MIN))
        .allow_burst(burst);
    governor::RateLimiter::keyed(quota)
}

/// Counters for `/v1/health` and the heartbeat.
#[derive(Default)]
pub struct Counters {
    /// Requests answered 200.
    pub localized: AtomicU64,
    /// 4xx answers.
    pub client_errors: AtomicU64,
    /// 503 answers.
    pub unavailable: AtomicU64,
    /// Static map version of the last answer.
    pub map_version: AtomicU64,
}

/// Shared state of the server.
pub struct AppState {
    tokens: TokenCache,
    limits: Limits,
    jobs: mpsc::Sender<Job>,
    limiter: DeviceLimiter,
    next_query: AtomicU64,
    /// Counters.
    pub counters: Counters,
    /// The last queries' outcomes, for the operator's page.
    pub recent: Arc<RecentQueries>,
}

impl AppState {
    /// State for tokens in `tokens_path`, queries onto `jobs`.
    pub fn new(tokens_path: PathBuf, limits: Limits, jobs: mpsc::Sender<Job>) -> Arc<Self> {
        Arc::new(Self {
            tokens: TokenCache::new(tokens_path),
            limits,
            jobs,
            limiter: device_limiter(&limits),
            next_query: AtomicU64::new(1),
            counters: Counters::default(),
            recent: Arc::new(RecentQueries::default()),
        })
    }

    /// Counts a query's outcome and keeps it for the operator's page.
    fn finish(
        &self,
        device: &str,
        result: &Result<Json<LocalizeAnswer>, ApiError>,
        started: Instant,
    ) {
        let counter = match result {
            Ok(_) => &self.counters.localized,
            Err(e) if e.status == StatusCode::SERVICE_UNAVAILABLE => &self.counters.unavailable,
            Err(_) => &self.counters.client_errors,
        };
        counter.fetch_add(1, Ordering::Relaxed);
        let unix_ms = evsbox_schemas::message_header::wall_clock_ns() / 1_000_000;
        let total_ms = started.elapsed().as_secs_f64() * 1e3;
        self.recent.push(match result {
            Ok(Json(a)) => QueryRecord {
                unix_ms,
                device: device.to_string(),
                status: 200,
                code: "localized".into(),
                reason: a.method_note.clone(),
                position: Some(a.pose.position),
                accuracy_m: Some(a.accuracy.position_m),
                inliers: Some([a.inliers.static_map, a.inliers.dynamic]),
                total_ms,
            },
            Err(e) => QueryRecord {
                unix_ms,
                device: device.to_string(),
                status: e.status.as_u16(),
                code: e.code.to_string(),
                reason: e.message.clone(),
                position: None,
                accuracy_m: None,
                inliers: None,
                total_ms,
            },
        });
    }

    /// The device id of a valid bearer token; the file is re-read when it changes, so that
    /// `evsbox token issue|revoke` takes effect without a restart.
    fn authenticate(&self, headers: &HeaderMap) -> Result<String, ApiError> {
        let bearer = headers
            .get(axum::http::header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(evsbox_api::tokens::bearer)
            .ok_or_else(|| ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", "send `Authorization: Bearer <token>` (issue one with `evsbox token issue NAME`)"))?;
        self.tokens
            .with(|store| {
                if store.live() == 0 {
                    return Err(ApiError::new(
                        StatusCode::UNAUTHORIZED,
                        "unauthorized",
                        "no device tokens issued: run `evsbox token issue NAME` on the box",
                    ));
                }
                store.verify(bearer).map(str::to_string).ok_or_else(|| {
                    ApiError::new(
                        StatusCode::UNAUTHORIZED,
                        "unauthorized",
                        "unknown or revoked token",
                    )
                })
            })
            .unwrap_or_else(|| {
                Err(ApiError::new(
                    StatusCode::UNAUTHORIZED,
                    "unauthorized",
                    "the token file cannot be read",
                ))
            })
    }

    /// Token bucket per device.
    fn admit(&self, device: &str) -> Result<(), ApiError> {
        use governor::clock::Clock;
        let Err(not_until) = self.limiter.check_key(&device.to_string()) else {
            return Ok(());
        };
        let wait = not_until
            .wait_time_from(governor::clock::DefaultClock::default().now())
            .as_secs_f64()
            .ceil()
            .max(1.0);
        Err(ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            "rate_limited",
            &format!(
                "over {} queries/s for this device; retry in {wait} s",
                self.limits.rate_per_s
            ),
        )
        .retry_after(wait as u64))
    }
}

/// A JSON error answer.
#[derive(Debug)]
pub struct ApiError {
    status: StatusCode,
    code: &'static str,
    message: String,
    retry_after: Option<u64>,
}

impl ApiError {
    fn new(status: StatusCode, code: &'static str, message: &str) -> Self {
        Self {
            status,
            code,
            message: message.to_string(),
            retry_after: None,
        }
    }

    fn bad(message: impl std::fmt::Display) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "malformed", &message.to_string())
    }

    fn internal() -> Self {
        Self::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            "internal error",
        )
    }

    /// The stream's form: the error object with the HTTP status it would have had.
    fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(StreamErrorAnswer {
            status: self.status.as_u16(),
            error: self.body(),
        })
        .unwrap_or_default()
    }

    fn body(&self) -> ErrorBody {
        ErrorBody {
            code: self.code.to_string(),
            message: self.message.clone(),
        }
    }

    fn retry_after(mut self, seconds: u64) -> Self {
        self.retry_after = Some(seconds);
        self
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = Json(ErrorAnswer { error: self.body() });
        let mut response = (self.status, body).into_response();
        // A body refused for its size is left unread on the connection, so the connection
        // cannot carry another request: say so, or a client that pools connections sends its
        // next request into the closing socket ("peer disconnected").
        if self.status == StatusCode::PAYLOAD_TOO_LARGE {
            response.headers_mut().insert(
                axum::http::header::CONNECTION,
                axum::http::HeaderValue::from_static("close"),
            );
        }
        // Every 401 names the scheme to use (RFC 9110 §11.6.1).
        if self.status == StatusCode::UNAUTHORIZED {
            response.headers_mut().insert(
                axum::http::header::WWW_AUTHENTICATE,
                axum::http::HeaderValue::from_static("Bearer realm=\"evsbox\""),
            );
        }
        if let Some(s) = self.retry_after {
            if let Ok(v) = s.to_string().parse() {
                response
                    .headers_mut()
                    .insert(axum::http::header::RETRY_AFTER, v);
            }
        }
        response
    }
}

/// The camera models a query may name: COLMAP's names of the models the optimizer converts
/// (`evsbox_vision::colmap_camera`, the one list that the parser, `/v1/map` and the
/// optimizer read); their ids go on the wire.
const CAMERA_MODELS: [&str; 7] = evsbox_vision::colmap_camera::CONVERTIBLE;

fn model_id(name: &str) -> Option<u32> {
    CAMERA_MODELS
        .contains(&name)
        .then(|| evsbox_vision::colmap_camera::model_by_name(name).map(|m| m.id))
        .flatten()
}

/// Decodes a JPEG or PNG query image to gray, refusing before any decoding what its header
/// shows to be wrong: an image that declares more than `max_pixels` (a 100 KiB PNG can
/// declare 30000×30000 and would take gigabytes to decode), and a truncated file (no JPEG
/// end-of-image marker, no PNG IEND chunk), which a decoder would otherwise fill with gray.
fn decode_gray(bytes: &[u8], max_pixels: usize) -> Result<(u32, u32, Vec<u8>), ApiError> {
    use evsbox_vision::image_codec;
    let Some(format) = image_codec::sniff(bytes) else {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            "the image must be JPEG or PNG",
        ));
    };
    let is_png = format == image::ImageFormat::Png;
    let undecodable = || {
        ApiError::new(
            StatusCode::BAD_REQUEST,
            "malformed",
            "the image cannot be decoded (truncated or corrupt)",
        )
    };
    let declared = imagesize::blob_size(bytes).map_err(|_| undecodable())?;
    if declared.width.saturating_mul(declared.height) > max_pixels {
        return Err(ApiError::bad(format!(
            "the image declares {}×{}, more pixels than the camera's {max_pixels}",
            declared.width, declared.height
        )));
    }
    if !is_complete(bytes, is_png) {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "malformed",
            "the image is truncated (no end-of-image marker)",
        ));
    }
    let gray = image_codec::decode_gray(bytes).map_err(|_| undecodable())?;
    Ok((gray.width, gray.height, gray.pixels))
}

/// Whether an encoded image ends as its format requires: a JPEG with its EOI marker (a few
/// padding bytes after it are tolerated, as some cameras write them), a PNG with its IEND
/// chunk.
fn is_complete(bytes: &[u8], is_png: bool) -> bool {
    if is_png {
        // The IEND chunk: length 0, type, CRC — the last 12 bytes.
        return bytes.len() >= 12 && &bytes[bytes.len() - 8..bytes.len() - 4] == b"IEND";
    }
    let tail = &bytes[bytes.len().saturating_sub(16)..];
    tail.windows(2).any(|w| w == [0xFF, 0xD9])
}

/// How long a refused request's body is read (and dropped) before the answer goes out.
const REFUSED_BODY_WAIT: Duration = Duration::from_secs(2);

/// Reads and drops what comes of a refused request's body, keeping none of it, until it ends
/// or `wait` passes: a client still sending would otherwise see a broken pipe instead of the
/// answer.
async fn discard_body(body: axum::body::Body, wait: Duration) {
    use http_body_util::BodyExt;
    let mut body = body;
    let drain = async { while let Some(Ok(_frame)) = body.frame().await {} };
    let _ = tokio::time::timeout(wait, drain).await;
}

async fn localize(
    State(state): State<Arc<AppState>>,
    request: axum::extract::Request,
) -> Result<Json<LocalizeAnswer>, ApiError> {
    use axum::extract::FromRequest;
    let started = Instant::now();
    let headers = request.headers().clone();
    // A body declared over the limit is refused from the header, never parsed: what comes
    // of it is dropped for at most REFUSED_BODY_WAIT (a gigabyte that never comes holds
    // nothing open for long), then the 413 goes out and the connection closes.
    let declared = headers
        .get(axum::http::header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok());
    let too_large = declared.filter(|&n| n > state.limits.max_body_bytes as u64);
    let mut who = String::new();
    let result = match too_large {
        Some(n) => {
            discard_body(request.into_body(), REFUSED_BODY_WAIT).await;
            Err(ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                "too_large",
                &format!(
                    "the body declares {n} bytes, over the {}-byte limit",
                    state.limits.max_body_bytes
                ),
            ))
        }
        None => match state
            .authenticate(&headers)
            .and_then(|device| state.admit(&device).map(|_| device))
        {
            Ok(device) => {
                let multipart = Multipart::from_request(request, &state).await;
                who = device;
                localize_inner(&state, &who, multipart, started).await
            }
            Err(e) => {
                // Refused bodies cost no memory: dropped as they come (see discard_body).
                discard_body(request.into_body(), REFUSED_BODY_WAIT).await;
                Err(e)
            }
        },
    };
    state.finish(&who, &result, started);
    match &result {
        Ok(Json(answer)) => tracing::debug!(
            daemon = "gateway",
            id = answer.id.as_str(),
            ms = started.elapsed().as_millis() as u64,
            "query answered"
        ),
        // A flooding client must not flood the journal: refusals are debug, outages warn.
        Err(e) if e.status.is_server_error() => tracing::warn!(
            daemon = "gateway",
            status = e.status.as_u16(),
            code = e.code,
            error = %e.message,
            "query not served"
        ),
        Err(e) => tracing::debug!(
            daemon = "gateway",
            status = e.status.as_u16(),
            code = e.code,
            error = %e.message,
            "query refused"
        ),
    }
    result
}

/// Whether a multipart error is the body limit being reached: axum reports it as 413 when the
/// limit trips between fields, but a field cut off by it surfaces as a stream error whose
/// source chain holds the `LengthLimitError`.
fn over_body_limit(e: &axum::extract::multipart::MultipartError) -> bool {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        return true;
    }
    let mut source = std::error::Error::source(e);
    while let Some(cause) = source {
        if cause.is::<http_body_util::LengthLimitError>() {
            return true;
        }
        source = cause.source();
    }
    false
}

/// The answer to a multipart error: 413 for the body limit, 400 with the parser's words
/// otherwise.
fn multipart_error(e: &axum::extract::multipart::MultipartError, limit: usize) -> ApiError {
    if over_body_limit(e) {
        ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "too_large",
            &format!("the body exceeds {limit} bytes"),
        )
    } else {
        ApiError::bad(e.body_text())
    }
}

async fn localize_inner(
    state: &Arc<AppState>,
    device: &str,
    multipart: Result<Multipart, axum::extract::multipart::MultipartRejection>,
    started: Instant,
) -> Result<Json<LocalizeAnswer>, ApiError> {
    let mut multipart = multipart.map_err(|e| {
        ApiError::bad(format!(
            "expected multipart/form-data with `image` and `request`: {e}"
        ))
    })?;
    let (mut image, mut request) = (None, None);
    loop {
        let field = match multipart.next_field().await {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(e) => return Err(multipart_error(&e, state.limits.max_body_bytes)),
        };
        let name = field.name().unwrap_or("").to_string();
        let bytes = field
            .bytes()
            .await
            .map_err(|e| multipart_error(&e, state.limits.max_body_bytes))?;
        match name.as_str() {
            "image" => image = Some(bytes),
            "request" => request = Some(bytes),
            other => {
                return Err(ApiError::bad(format!(
                    "unknown part `{other}` (expected `image` and `request`)"
                )))
            }
        }
    }
    let request = request.ok_or_else(|| ApiError::bad("missing part `request`"))?;
    let image = image.ok_or_else(|| ApiError::bad("missing part `image`"))?;
    answer_query(state, device, &request, image.to_vec(), started).await
}

/// One query from its request JSON and image bytes, as both the POST and the stream take it.
async fn answer_query(
    state: &Arc<AppState>,
    device: &str,
    request: &[u8],
    image: Vec<u8>,
    started: Instant,
) -> Result<Json<LocalizeAnswer>, ApiError> {
    let request: LocalizeRequest =
        serde_json::from_slice(request).map_err(|e| ApiError::bad(format!("request JSON: {e}")))?;
    let method = request.check().map_err(ApiError::bad)?;
    let camera = &request.camera;
    let model = model_id(&camera.model).ok_or_else(|| {
        ApiError::bad(format!(
            "unknown camera model `{}` (COLMAP names: {})",
            camera.model,
            CAMERA_MODELS.join(", ")
        ))
    })?;
    // The optimizer converts the same way; refusing here answers at once, with the reason.
    if let Some(colmap) = evsbox_vision::colmap_camera::model_by_id(model) {
        evsbox_vision::colmap_camera::camera_from_colmap(
            colmap,
            camera.width,
            camera.height,
            &camera.params,
        )
        .map_err(|e| ApiError::bad(format!("camera: {e}")))?;
    }
    let pixels_claimed = camera.width as usize * camera.height as usize;
    if pixels_claimed > state.limits.max_image_pixels {
        return Err(ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "too_large",
            &format!(
                "{}×{} is over the {}-pixel limit",
                camera.width, camera.height, state.limits.max_image_pixels
            ),
        ));
    }
    let (w, h, gray) = tokio::task::spawn_blocking(move || decode_gray(&image, pixels_claimed))
        .await
        .map_err(|_| ApiError::internal())??;
    if (w, h) != (camera.width, camera.height) {
        return Err(ApiError::bad(format!(
            "the image is {w}×{h}, the camera says {}×{}",
            camera.width, camera.height
        )));
    }
    let mut header = LocalizeRequestHeader::zeroed();
    header.query_id = state.next_query.fetch_add(1, Ordering::Relaxed);
    header.t_us = request.timestamp;
    header.camera.model = model;
    header.camera.width = w;
    header.camera.height = h;
    header.camera.param_count = camera.params.len() as u32;
    header.camera.params[..camera.params.len()].copy_from_slice(&camera.params);
    header.method = method as u32;
    if let Some(prior) = &request.prior {
        header.prior.valid = 1;
        header.prior.position = prior.position;
        header.prior.orientation = prior.orientation;
        header.prior.sigma_position_m = prior.position_sigma_m.unwrap_or(0.0);
        header.prior.sigma_orientation_deg = prior.orientation_sigma_deg.unwrap_or(0.0);
    }
    header.client_id = evsbox_schemas::fixed_str::FixedStr::new(device);
    // Only a device an operator allowed may teach the lifelong map (issue #23).
    header.contributes = u32::from(
        state
            .tokens
            .with(|store| store.contributes(device))
            .unwrap_or(false),
    );
    // Checked above (at most MAX_MOTION_SAMPLES, finite, increasing), so it fits.
    if let Some(motion) = &request.motion {
        evsbox_api::request::motion_to_wire(motion, &mut header.motion);
    }
    let (tx, rx) = oneshot::channel();
    state
        .jobs
        .try_send(Job {
            header,
            pixels: gray,
            reply: tx,
        })
        .map_err(|_| {
            ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "busy",
                "the optimizer's queue is full; retry shortly",
            )
            .retry_after(1)
        })?;
    let reply = tokio::time::timeout(state.limits.optimizer_timeout, rx)
        .await
        .ok()
        .and_then(Result::ok)
        .flatten()
        .ok_or_else(|| {
            ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "optimizer_unavailable",
                "the optimizer did not answer (is evsbox-optimizer running?)",
            )
            .retry_after(2)
        })?;
    state
        .counters
        .map_version
        .store(reply.map_version, Ordering::Relaxed);
    let reason = reply.reason.as_str().to_string();
    match reply.status {
        s if s == LocalizeStatus::Localized as u32 => Ok(Json(LocalizeAnswer {
            id: request.id,
            pose: PoseJson {
                position: reply.position,
                orientation: reply.orientation,
                frame: "map".into(),
            },
            accuracy: AccuracyJson {
                position_m: reply.accuracy_position_m,
                orientation_deg: reply.accuracy_orientation_deg,
            },
            inliers: InliersJson {
                static_map: reply.inliers_static,
                dynamic: reply.inliers_dynamic,
            },
            map_version: reply.map_version,
            timings_ms: TimingsJson {
                total: started.elapsed().as_secs_f64() * 1e3,
                optimizer: reply.timings_ms[0] as f64,
            },
            method_note: reason,
            holder: holder_json(&reply.holder),
        })),
        s if s == LocalizeStatus::NotLocalized as u32 => Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "not_localized",
            &reason,
        )),
        s if s == LocalizeStatus::InvalidRequest as u32 => Err(ApiError::bad(reason)),
        _ => Err(
            ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "map_unavailable", &reason)
                .retry_after(5),
        ),
    }
}

/// The reply's holder association as the API's JSON; None when the request sent no motion.
fn holder_json(holder: &evsbox_schemas::gateway_to_optimizer::HolderReply) -> Option<HolderJson> {
    use evsbox_schemas::gateway_to_optimizer::HolderStatus;
    match holder.status {
        s if s == HolderStatus::Associated as u32 => Some(HolderJson {
            status: "associated".into(),
            track_id: Some(holder.track_id),
            odometry_yaw_deg: Some(holder.yaw_rad.to_degrees()),
            odometry_yaw_sigma_deg: Some(holder.yaw_sigma_rad.to_degrees()),
            residual_m: Some(holder.residual_m),
            floor_position: Some(holder.floor),
            reason: None,
        }),
        s if s == HolderStatus::Refused as u32 => Some(HolderJson {
            status: "refused".into(),
            track_id: None,
            odometry_yaw_deg: None,
            odometry_yaw_sigma_deg: None,
            residual_m: None,
            floor_position: None,
            reason: Some(holder.reason.as_str().to_string()),
        }),
        _ => None,
    }
}

/// `GET /v1/stream`: a WebSocket for continuous queries (1–2 Hz from a walking phone). Each
/// query is one binary message — 4 bytes little-endian length of the request JSON, the JSON,
/// then the JPEG/PNG bytes — and each answer one text message: the POST's JSON, or
/// `{"status": <HTTP status>, "error": {code, message}}`. The token is checked at the upgrade;
/// the device's rate limit applies per message.
async fn stream(
    State(state): State<Arc<AppState>>,
    headers: HeaderMap,
    upgrade: Result<
        axum::extract::ws::WebSocketUpgrade,
        axum::extract::ws::rejection::WebSocketUpgradeRejection,
    >,
) -> Result<Response, ApiError> {
    // The token first: a client without one learns that (401), not how to upgrade.
    let device = state.authenticate(&headers)?;
    let upgrade = upgrade.map_err(|e| {
        ApiError::bad(format!(
            "/v1/stream is a WebSocket: send the upgrade headers ({})",
            e.body_text()
        ))
    })?;
    let limit = state.limits.max_body_bytes;
    Ok(upgrade
        .max_message_size(limit)
        .on_upgrade(move |socket| serve_stream(state, device, socket)))
}

async fn serve_stream(
    state: Arc<AppState>,
    device: String,
    mut socket: axum::extract::ws::WebSocket,
) {
    use axum::extract::ws::Message;
    while let Some(Ok(message)) = socket.recv().await {
        let started = Instant::now();
        let bytes = match message {
            Message::Binary(b) => b,
            Message::Close(_) => break,
            Message::Ping(_) | Message::Pong(_) => continue,
            Message::Text(_) => {
                let e = ApiError::bad(
                    "send each query as one binary message: u32 LE JSON length, JSON, image",
                );
                if socket
                    .send(Message::Text(e.to_json().to_string().into()))
                    .await
                    .is_err()
                {
                    break;
                }
                continue;
            }
        };
        let result = match state.admit(&device) {
            Err(e) => Err(e),
            Ok(()) => {
                let split = (bytes.len() >= 4)
                    .then(|| u32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]) as usize)
                    .filter(|&n| 4 + n <= bytes.len());
                match split {
                    None => Err(ApiError::bad(
                        "message too short for its declared JSON length",
                    )),
                    Some(n) => {
                        answer_query(
                            &state,
                            &device,
                            &bytes[4..4 + n],
                            bytes[4 + n..].to_vec(),
                            started,
                        )
                        .await
                    }
                }
            }
        };
        state.finish(&device, &result, started);
        let text = match result {
            Ok(Json(answer)) => serde_json::to_string(&answer).unwrap_or_default(),
            Err(e) => e.to_json().to_string(),
        };
        if socket.send(Message::Text(text.into())).await.is_err() {
            break;
        }
    }
}

async fn health(State(state): State<Arc<AppState>>) -> Json<Health> {
    let c = &state.counters;
    Json(Health {
        status: "ok".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        queue_free: state.jobs.capacity(),
        localized: c.localized.load(Ordering::Relaxed),
        client_errors: c.client_errors.load(Ordering::Relaxed),
        unavailable: c.unavailable.load(Ordering::Relaxed),
    })
}

async fn map(
    State(state): State<Arc<AppState>>,
    headers: HeaderMap,
) -> Result<Json<MapInfo>, ApiError> {
    state.authenticate(&headers)?;
    Ok(Json(MapInfo {
        frame: "map".into(),
        map_version: state.counters.map_version.load(Ordering::Relaxed),
        camera_models: CAMERA_MODELS.map(String::from).to_vec(),
        methods: MethodId::names().map(String::from).to_vec(),
        max_image_pixels: state.limits.max_image_pixels,
    }))
}

async fn method_not_allowed() -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        "this endpoint does not take that method (see docs/openapi.json)",
    )
}

/// HTTP/1.1 requires `Host` (RFC 9112 §3.2); HTTP/2 carries the authority in the URI.
async fn require_host(request: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let has_host = request.headers().contains_key(axum::http::header::HOST)
        || request.uri().authority().is_some();
    if !has_host {
        return ApiError::bad("the request has no Host header").into_response();
    }
    next.run(request).await
}

async fn not_found() -> ApiError {
    ApiError::new(
        StatusCode::NOT_FOUND,
        "not_found",
        "no such endpoint (see docs/openapi.json)",
    )
}

/// The router.
pub fn router(state: Arc<AppState>) -> Router {
    let limit = state.limits.max_body_bytes;
    Router::new()
        .route("/v1/localize", post(localize))
        .route("/v1/health", get(health))
        .route("/v1/map", get(map))
        .route("/v1/stream", get(stream))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(axum::middleware::from_fn(require_host))
        .layer(DefaultBodyLimit::max(limit))
        .with_state(state)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png_of(width: u32, height: u32) -> Vec<u8> {
        let mut bytes = Vec::new();
        let mut encoder = png::Encoder::new(&mut bytes, width, height);
        encoder.set_color(png::ColorType::Grayscale);
        let mut writer = encoder.write_header().unwrap();
        writer
            .write_image_data(&vec![128u8; (width * height) as usize])
            .unwrap();
        drop(writer);
        bytes
    }

    #[test]
    fn an_image_is_judged_by_its_header_before_it_is_decoded() {
        let (w, h, gray) = decode_gray(&png_of(48, 36), 48 * 36).unwrap();
        assert_eq!((w, h, gray.len()), (48, 36, 48 * 36));
        // A bomb: its header declares 30000×30000 (the IDAT would inflate to 900 MB): refused
        // from the header, nothing decoded.
        let mut bomb = png_of(48, 36);
        bomb[16..20].copy_from_slice(&30000u32.to_be_bytes());
        bomb[20..24].copy_from_slice(&30000u32.to_be_bytes());
        let e = decode_gray(&bomb, 480 * 360).unwrap_err();
        assert_eq!(e.status, StatusCode::BAD_REQUEST, "{}", e.message);
        assert!(e.message.contains("30000×30000"), "{}", e.message);
        // Truncated files are malformed (400), whatever a decoder would make of them.
        let whole = png_of(48, 36);
        let e = decode_gray(&whole[..whole.len() - 20], 48 * 36).unwrap_err();
        assert_eq!(e.status, StatusCode::BAD_REQUEST, "{}", e.message);
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new(&mut jpeg)
            .encode(&[90u8; 48 * 36], 48, 36, image::ExtendedColorType::L8)
            .unwrap();
        assert_eq!(decode_gray(&jpeg, 48 * 36).unwrap().0, 48);
        let e = decode_gray(&jpeg[..jpeg.len() * 2 / 3], 48 * 36).unwrap_err();
        assert_eq!(e.status, StatusCode::BAD_REQUEST, "{}", e.message);
        assert!(e.message.contains("truncated"), "{}", e.message);
    }

    #[test]
    fn a_device_gets_its_burst_then_waits_for_the_rate() {
        let limits = Limits {
            rate_per_s: 0.5,
            burst: 3.0,
            ..Limits::default()
        };
        let (jobs, _queue) = mpsc::channel(1);
        let state = AppState::new(PathBuf::from("/nonexistent"), limits, jobs);
        for _ in 0..3 {
            assert!(state.admit("phone-a").is_ok());
        }
        let refused = state.admit("phone-a").unwrap_err();
        assert_eq!(refused.status, StatusCode::TOO_MANY_REQUESTS);
        assert_eq!(refused.retry_after, Some(2), "one query per 2 s");
        assert!(
            state.admit("phone-b").is_ok(),
            "other devices keep their own bucket"
        );
    }
}

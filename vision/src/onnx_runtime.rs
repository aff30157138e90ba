//! ONNX Runtime, loaded at run time from a shared library the box installs
//! (`deploy/prereqs.sh` puts it in /opt/evsbox/lib), never downloaded.
//!
//! Owns: finding the library (explicit path, `ORT_DYLIB_PATH`, the default location), loading
//! it once per process, the one ONNX Runtime environment, and session creation. Never:
//! panics when the library is missing (`ort::init()` would): callers get [`OrtLoadError`]
//! saying what to install, and fall back to the classical backends.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::Environment;
use ort::session::Session;

/// Where `deploy/prereqs.sh` installs the library.
pub const DEFAULT_ORT_LIBRARY: &str = "/opt/evsbox/lib/libonnxruntime.so";
/// Environment variable naming the library (the `ort` crate's convention).
pub const ORT_DYLIB_ENV: &str = "ORT_DYLIB_PATH";

/// Why ONNX Runtime is not available.
#[derive(Debug, Clone, thiserror::Error)]
pub enum OrtLoadError {
    /// No library at any of the places looked at.
    #[error("ONNX Runtime library not found (looked at: {}); install it with `sudo deploy/prereqs.sh`, or set ORT_DYLIB_PATH to a libonnxruntime.so of version 1.24 or newer", .tried.join(", "))]
    NotFound {
        /// paths tried
        tried: Vec<String>,
    },
    /// The file exists but could not be loaded (wrong version, architecture, or not ORT).
    #[error("cannot load ONNX Runtime from {path}: {cause}")]
    Load {
        /// library path
        path: String,
        /// loader's reason
        cause: String,
    },
    /// The environment could not be created.
    #[error("ONNX Runtime environment: {0}")]
    Environment(String),
}

/// Why a model could not be turned into a session or run.
#[derive(Debug, thiserror::Error)]
pub enum OrtSessionError {
    /// Runtime unavailable.
    #[error(transparent)]
    Runtime(#[from] OrtLoadError),
    /// ONNX Runtime rejected the model or the call.
    #[error("ONNX Runtime: {0}")]
    Ort(String),
}

/// A loaded runtime.
pub struct OnnxRuntime {
    /// Library it was loaded from.
    pub library: PathBuf,
    environment: Environment,
}

static RUNTIME: OnceLock<Result<OnnxRuntime, OrtLoadError>> = OnceLock::new();

/// The candidate paths in order: `configured`, `$ORT_DYLIB_PATH`, [`DEFAULT_ORT_LIBRARY`].
pub fn candidate_paths(configured: Option<&Path>) -> Vec<PathBuf> {
    let mut paths = Vec::new();
    if let Some(p) = configured {
        paths.push(p.to_path_buf());
    }
    if let Some(p) = std::env::var_os(ORT_DYLIB_ENV) {
        paths.push(PathBuf::from(p));
    }
    paths.push(PathBuf::from(DEFAULT_ORT_LIBRARY));
    paths
}

/// The first existing candidate.
pub fn find_library(configured: Option<&Path>) -> Result<PathBuf, OrtLoadError> {
    first_existing(&candidate_paths(configured))
}

/// The first of `candidates` that is a file, or NotFound naming them all.
fn first_existing(candidates: &[PathBuf]) -> Result<PathBuf, OrtLoadError> {
    candidates
        .iter()
        .find(|p| p.is_file())
        .cloned()
        .ok_or_else(|| OrtLoadError::NotFound {
            tried: candidates.iter().map(|p| p.display().to_string()).collect(),
        })
}

/// Checks that `path` looks like a shared library (ELF) before handing it to the loader, so
/// that a wrong path gives a clear error instead of a loader message about bad headers.
pub fn check_library_file(path: &Path) -> Result<(), OrtLoadError> {
    let mut magic = [0u8; 4];
    let ok = std::fs::File::open(path)
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut magic))
        .is_ok();
    if ok && magic == *b"\x7fELF" {
        Ok(())
    } else {
        Err(OrtLoadError::Load {
            path: path.display().to_string(),
            cause:
                "not a shared library (no ELF header); point ORT_DYLIB_PATH at libonnxruntime.so"
                    .into(),
        })
    }
}

fn load(configured: Option<&Path>) -> Result<OnnxRuntime, OrtLoadError> {
    let library = find_library(configured)?;
    check_library_file(&library)?;
    let builder = ort::init_from(&library).map_err(|e| OrtLoadError::Load {
        path: library.display().to_string(),
        cause: e.to_string(),
    })?;
    let environment = builder
        .with_name("evsbox")
        .build()
        .map_err(|e| OrtLoadError::Environment(e.to_string()))?;
    Ok(OnnxRuntime {
        library,
        environment,
    })
}

impl OnnxRuntime {
    /// Loads the runtime once per process; later calls return the first outcome (the library
    /// cannot be unloaded and reloaded from another path).
    pub fn get(configured: Option<&Path>) -> Result<&'static OnnxRuntime, OrtLoadError> {
        RUNTIME
            .get_or_init(|| load(configured))
            .as_ref()
            .map_err(Clone::clone)
    }

    /// A session for an in-memory model, with `intra_threads` threads per inference.
    pub fn session_from_memory(
        &self,
        model: &[u8],
        intra_threads: usize,
    ) -> Result<Session, OrtSessionError> {
        Session::builder(&self.environment)
            .map_err(|e| OrtSessionError::Ort(e.to_string()))?
            .with_intra_threads(intra_threads)
            .map_err(|e| OrtSessionError::Ort(e.to_string()))?
            .commit_from_memory(model)
            .map_err(|e| OrtSessionError::Ort(e.to_string()))
    }

    /// A session for a model file.
    pub fn session_from_file(
        &self,
        model: &Path,
        intra_threads: usize,
    ) -> Result<Session, OrtSessionError> {
        Session::builder(&self.environment)
            .map_err(|e| OrtSessionError::Ort(e.to_string()))?
            .with_intra_threads(intra_threads)
            .map_err(|e| OrtSessionError::Ort(e.to_string()))?
            .commit_from_file(model)
            .map_err(|e| OrtSessionError::Ort(format!("{}: {e}", model.display())))
    }
}

#[cfg(test)]
pub(crate) mod tiny_model {
    //! A hand-encoded ONNX model `y = x + x` (float, shape [n]) for tests: a few protobuf
    //! fields written directly, so no model file or generator is needed.

    fn varint(out: &mut Vec<u8>, mut v: u64) {
        loop {
            let byte = (v & 0x7f) as u8;
            v >>= 7;
            if v == 0 {
                out.push(byte);
                return;
            }
            out.push(byte | 0x80);
        }
    }

    fn field_varint(out: &mut Vec<u8>, field: u64, v: u64) {
        varint(out, field << 3);
        varint(out, v);
    }

    fn field_bytes(out: &mut Vec<u8>, field: u64, bytes: &[u8]) {
        varint(out, (field << 3) | 2);
        varint(out, bytes.len() as u64);
        out.extend_from_slice(bytes);
    }

    fn value_info(name: &str, n: u64) -> Vec<u8> {
        let mut dim = Vec::new();
        field_varint(&mut dim, 1, n); // dim_value
        let mut shape = Vec::new();
        field_bytes(&mut shape, 1, &dim); // dim
        let mut tensor = Vec::new();
        field_varint(&mut tensor, 1, 1); // elem_type FLOAT
        field_bytes(&mut tensor, 2, &shape);
        let mut type_proto = Vec::new();
        field_bytes(&mut type_proto, 1, &tensor); // tensor_type
        let mut info = Vec::new();
        field_bytes(&mut info, 1, name.as_bytes());
        field_bytes(&mut info, 2, &type_proto);
        info
    }

    /// The model bytes for inputs of length `n`.
    pub fn add_self_model(n: u64) -> Vec<u8> {
        let mut node = Vec::new();
        field_bytes(&mut node, 1, b"x");
        field_bytes(&mut node, 1, b"x");
        field_bytes(&mut node, 2, b"y");
        field_bytes(&mut node, 4, b"Add");
        let mut graph = Vec::new();
        field_bytes(&mut graph, 1, &node);
        field_bytes(&mut graph, 2, b"double");
        field_bytes(&mut graph, 11, &value_info("x", n));
        field_bytes(&mut graph, 12, &value_info("y", n));
        let mut opset = Vec::new();
        field_varint(&mut opset, 2, 13);
        let mut model = Vec::new();
        field_varint(&mut model, 1, 8); // ir_version
        field_bytes(&mut model, 2, b"evsbox-test");
        field_bytes(&mut model, 7, &graph);
        field_bytes(&mut model, 8, &opset);
        model
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_library_is_an_error_that_says_what_to_install() {
        let missing = PathBuf::from("/nonexistent/libonnxruntime.so");
        let text = first_existing(std::slice::from_ref(&missing))
            .unwrap_err()
            .to_string();
        assert!(text.contains("/nonexistent/libonnxruntime.so"), "{text}");
        assert!(text.contains("deploy/prereqs.sh"), "{text}");
        // The first candidate that exists wins, whatever comes after it.
        let present = PathBuf::from("/etc/hostname");
        let chosen = first_existing(&[missing.clone(), present.clone(), missing]).unwrap();
        assert_eq!(chosen, present);
        // The configured path comes first, then the environment's, then the default.
        let paths = candidate_paths(Some(Path::new("/configured.so")));
        assert_eq!(paths.first(), Some(&PathBuf::from("/configured.so")));
        assert_eq!(paths.last(), Some(&PathBuf::from(DEFAULT_ORT_LIBRARY)));
        // /etc/hostname exists but is not a library: a Load error, not a panic.
        let err = check_library_file(Path::new("/etc/hostname")).unwrap_err();
        assert!(err.to_string().contains("not a shared library"), "{err}");
        assert!(check_library_file(Path::new("/nonexistent")).is_err());
    }

    /// Runs a real inference when the runtime is installed (`make test` installs it; the test
    /// fails loudly with the install hint otherwise, so it cannot pass vacuously in CI).
    #[test]
    fn runs_a_model_through_onnx_runtime() {
        let runtime = match OnnxRuntime::get(None) {
            Ok(r) => r,
            Err(e) if std::env::var_os("EVSBOX_ALLOW_NO_ORT").is_some() => {
                eprintln!("skipping: {e}");
                return;
            }
            Err(e) => panic!("{e} (set EVSBOX_ALLOW_NO_ORT=1 to skip on a machine without it)"),
        };
        let mut session = runtime
            .session_from_memory(&tiny_model::add_self_model(4), 1)
            .unwrap();
        let input =
            ort::value::Tensor::from_array(([4usize], vec![1.0f32, -2.0, 3.5, 0.0])).unwrap();
        let outputs = session.run(ort::inputs!["x" => input]).unwrap();
        let (shape, y) = outputs["y"].try_extract_tensor::<f32>().unwrap();
        assert_eq!(shape.to_vec(), vec![4i64]);
        assert_eq!(y, &[2.0, -4.0, 7.0, 0.0]);
    }
}

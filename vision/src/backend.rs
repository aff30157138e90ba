//! Choosing the feature backend: XFeat when its model is installed and ONNX Runtime loads,
//! ORB otherwise, with one sentence that says which and why (for the log and the heartbeat);
//! and opening the LighterGlue matcher the same way.
//!
//! Owns: the fallback rule. Never: configuration parsing or model provisioning.

use std::path::Path;

use crate::features::{FeatureError, FeatureExtractor, OrbExtractor};
use crate::onnx_runtime::OnnxRuntime;
use crate::xfeat::XFeatExtractor;

/// Which backend is wanted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preference {
    /// XFeat when available, else ORB.
    Auto,
    /// ORB only.
    Orb,
    /// XFeat or an error.
    XFeat,
    /// SIFT through OpenCV (always there, as ORB is).
    Sift,
}

impl Preference {
    /// From "auto", "orb", "xfeat" or "sift".
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "auto" => Some(Self::Auto),
            "orb" => Some(Self::Orb),
            "xfeat" => Some(Self::XFeat),
            "sift" => Some(Self::Sift),
            _ => None,
        }
    }
}

/// The chosen extractor.
pub struct Chosen {
    /// It.
    pub extractor: Box<dyn FeatureExtractor + Send>,
    /// What was chosen and why, for the log and the heartbeat.
    pub note: String,
    /// True when something is wrong now: XFeat is installed but could not be opened, and ORB
    /// runs instead (a warning, and the daemon reports itself degraded). ORB under `auto`
    /// where no model was installed is what that configuration asks for, not a fault.
    pub fallback: bool,
}

impl Chosen {
    /// Says the choice once in the log: a warning for a fallback.
    pub fn log(&self) {
        if self.fallback {
            tracing::warn!(feature_note = %self.note, "feature backend");
        } else {
            tracing::info!(feature_note = %self.note, "feature backend");
        }
    }
}

/// The extractor for `preference`, and a sentence saying what was chosen and why.
pub fn choose_extractor(
    preference: Preference,
    models_dir: &Path,
    max_features: usize,
    intra_threads: usize,
) -> Result<Chosen, FeatureError> {
    let model = models_dir.join("xfeat").join("xfeat.onnx");
    let orb = |note: String, fallback: bool| -> Result<Chosen, FeatureError> {
        Ok(Chosen {
            extractor: Box::new(OrbExtractor::new(max_features)?),
            note,
            fallback,
        })
    };
    if preference == Preference::Orb {
        return orb("features: ORB (configured)".into(), false);
    }
    if preference == Preference::Sift {
        return Ok(Chosen {
            extractor: Box::new(crate::sift::SiftExtractor::new(max_features)?),
            note: "features: SIFT (configured)".into(),
            fallback: false,
        });
    }
    let installed = model.is_file();
    let xfeat = if installed {
        OnnxRuntime::get(None)
            .map_err(|e| FeatureError::Backend(e.to_string()))
            .and_then(|runtime| XFeatExtractor::open(runtime, &model, intra_threads, max_features))
    } else {
        Err(FeatureError::Backend(format!(
            "no XFeat model at {} (install it with `evsbox models install xfeat`)",
            model.display()
        )))
    };
    match (xfeat, preference) {
        (Ok(x), _) => Ok(Chosen {
            extractor: Box::new(x),
            note: format!("features: XFeat ({})", model.display()),
            fallback: false,
        }),
        (Err(e), Preference::XFeat) => Err(e),
        (Err(e), _) if installed => orb(format!("features: ORB fallback: {e}"), true),
        (Err(e), _) => orb(format!("features: ORB (auto: {e})"), false),
    }
}

/// The LighterGlue matcher installed in `models_dir` (`evsbox models install lighterglue`),
/// or why it cannot run.
pub fn open_lighterglue(
    models_dir: &Path,
    intra_threads: usize,
) -> Result<crate::lighterglue::LighterGlueMatcher, FeatureError> {
    let model = models_dir.join("lighterglue").join("lighterglue.onnx");
    if !model.is_file() {
        return Err(FeatureError::Backend(format!(
            "no LighterGlue model at {} (install it with `evsbox models install lighterglue`)",
            model.display()
        )));
    }
    let runtime = OnnxRuntime::get(None).map_err(|e| FeatureError::Backend(e.to_string()))?;
    crate::lighterglue::LighterGlueMatcher::open(runtime, &model, intra_threads)
}

/// [`choose_extractor`] from the `[features]` values (`backend` already validated).
pub fn choose_configured(
    backend: &str,
    models_dir: &str,
    max_features: usize,
    intra_threads: usize,
) -> Result<Chosen, FeatureError> {
    let preference = Preference::parse(backend)
        .ok_or_else(|| FeatureError::Backend(format!("unknown feature backend `{backend}`")))?;
    choose_extractor(
        preference,
        Path::new(models_dir),
        max_features,
        intra_threads,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sift_is_chosen_by_name_and_needs_no_model() {
        let empty = std::env::temp_dir().join("evsbox-no-models-here");
        let chosen = choose_configured("sift", &empty.to_string_lossy(), 500, 1).unwrap();
        assert_eq!(
            chosen.extractor.kind(),
            crate::features::DescriptorKind::Sift
        );
        assert!(!chosen.fallback);
        assert!(chosen.note.contains("SIFT"), "{}", chosen.note);
        assert!(choose_configured("surf", &empty.to_string_lossy(), 500, 1).is_err());
    }

    #[test]
    fn without_a_model_auto_runs_orb_and_says_why() {
        let empty = std::env::temp_dir().join("evsbox-no-models-here");
        let chosen = choose_extractor(Preference::Auto, &empty, 500, 1).unwrap();
        assert_eq!(
            chosen.extractor.kind(),
            crate::features::DescriptorKind::Orb
        );
        // Nothing is broken: `auto` without a model is ORB by design.
        assert!(!chosen.fallback);
        let why = chosen.note;
        assert!(
            why.contains("ORB (auto") && why.contains("evsbox models install xfeat"),
            "{why}"
        );
        let e = choose_extractor(Preference::XFeat, &empty, 500, 1)
            .err()
            .unwrap();
        assert!(e.to_string().contains("no XFeat model"), "{e}");
        let orb = choose_extractor(Preference::Orb, &empty, 500, 1).unwrap();
        assert!(orb.note.contains("configured") && !orb.fallback);
    }

    #[test]
    fn an_installed_model_that_cannot_be_opened_is_a_fallback() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("xfeat")).unwrap();
        std::fs::write(dir.path().join("xfeat/xfeat.onnx"), b"not an ONNX graph").unwrap();
        let chosen = choose_extractor(Preference::Auto, dir.path(), 500, 1).unwrap();
        assert_eq!(
            chosen.extractor.kind(),
            crate::features::DescriptorKind::Orb
        );
        assert!(chosen.fallback, "{}", chosen.note);
        assert!(chosen.note.contains("ORB fallback"), "{}", chosen.note);
    }
}

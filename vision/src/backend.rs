//! Choosing the feature backend: XFeat when its model is installed and ONNX Runtime loads,
//! ORB otherwise, with one sentence that says which and why (for the log and the heartbeat).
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
}

impl Preference {
    /// From "auto", "orb" or "xfeat".
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "auto" => Some(Self::Auto),
            "orb" => Some(Self::Orb),
            "xfeat" => Some(Self::XFeat),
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
    /// True when XFeat was wanted but ORB runs instead (say it as a warning).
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
    let xfeat = if model.is_file() {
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
        (Err(e), _) => orb(format!("features: ORB fallback: {e}"), true),
    }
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
    fn without_a_model_auto_falls_back_to_orb_and_says_why() {
        let empty = std::env::temp_dir().join("evsbox-no-models-here");
        let chosen = choose_extractor(Preference::Auto, &empty, 500, 1).unwrap();
        assert_eq!(
            chosen.extractor.kind(),
            crate::features::DescriptorKind::Orb
        );
        assert!(chosen.fallback);
        let why = chosen.note;
        assert!(
            why.contains("ORB fallback") && why.contains("evsbox models install xfeat"),
            "{why}"
        );
        let e = choose_extractor(Preference::XFeat, &empty, 500, 1)
            .err()
            .unwrap();
        assert!(e.to_string().contains("no XFeat model"), "{e}");
        let orb = choose_extractor(Preference::Orb, &empty, 500, 1).unwrap();
        assert!(orb.note.contains("configured") && !orb.fallback);
    }
}

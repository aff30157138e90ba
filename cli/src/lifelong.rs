//! `evsbox map versions | rollback | diff | refresh`: the operator's side of the lifelong map
//! (issue #23). The store and the refresh are the static-map crate's; this module reads the
//! observations the optimizer kept, applies the retention limit and reports.
//!
//! Owns: argument handling and reports of the map store. Never: refresh logic
//! (`evsbox_static_map::refresh`) or the store's layout (`evsbox_static_map::store`).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use serde::Serialize;

use evsbox_static_map::diff::{diff, MapDiff};
use evsbox_static_map::observation;
use evsbox_static_map::refresh::{refresh_with, RefreshReport, RefreshSettings};
use evsbox_static_map::store::{FlaggedContributor, MapStore, Origin, VersionEntry};
use evsbox_static_map::MappedMap;

/// `evsbox map versions --store DIR`: every version, the current one marked.
#[derive(Debug, Clone, Serialize)]
pub struct Versions {
    /// The version served now.
    pub current: u64,
    /// Oldest first.
    pub versions: Vec<VersionEntry>,
    /// (time, from, to).
    pub rollbacks: Vec<(u64, u64, u64)>,
}

/// The store's versions.
pub fn versions(store: &Path) -> anyhow::Result<Versions> {
    let store = MapStore::at(store);
    Ok(Versions {
        current: store.current()?,
        versions: store.versions()?,
        rollbacks: store.rollbacks()?,
    })
}

/// Adds the map file `map` to the store as a new version (the operator's survey or rebuild).
pub fn add(store: &Path, map: &Path, note: &str) -> anyhow::Result<VersionEntry> {
    let model = MappedMap::open(map, true)?.to_model()?;
    let store = MapStore::at(store);
    let parent = store.current().ok();
    Ok(store.add(&model, parent, Origin::Added, note)?)
}

/// Human text of the versions.
pub fn render_versions(v: &Versions) -> String {
    let mut out = format!(
        "{:>3} {:>8} {:>8} {:>6} {:>10} {:<8} {:<20} note\n",
        "", "version", "parent", "looks", "points", "origin", "created (UTC)"
    );
    for e in &v.versions {
        out.push_str(&format!(
            "{:>3} {:>8} {:>8} {:>6} {:>10} {:<8} {:<20} {}\n",
            if e.version == v.current { "*" } else { "" },
            e.version,
            e.parent
                .map(|p| p.to_string())
                .unwrap_or_else(|| "-".into()),
            1 + e.appearances,
            e.points,
            match e.origin {
                Origin::Added => "added",
                Origin::Refresh => "refresh",
            },
            utc(e.created_unix_s),
            e.note
        ));
    }
    for (t, from, to) in &v.rollbacks {
        out.push_str(&format!("rolled back from {from} to {to} at {}\n", utc(*t)));
    }
    out
}

/// `YYYY-MM-DD hh:mm:ss` of Unix seconds (UTC), without a calendar crate: days to a civil
/// date by the algorithm of Howard Hinnant's `civil_from_days`.
fn utc(unix_s: u64) -> String {
    let days = (unix_s / 86_400) as i64;
    let secs = unix_s % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02} {:02}:{:02}:{:02}",
        secs / 3600,
        secs / 60 % 60,
        secs % 60
    )
}

/// `evsbox map rollback V`: serves V again; returns the version that was current.
pub fn rollback(store: &Path, version: u64) -> anyhow::Result<u64> {
    Ok(MapStore::at(store).rollback(version)?)
}

/// `evsbox map diff V1 V2`.
pub fn diff_versions(store: &Path, from: u64, to: u64, region_m: f64) -> anyhow::Result<MapDiff> {
    let store = MapStore::at(store);
    let a = store.open(from)?.to_model()?;
    let b = store.open(to)?.to_model()?;
    Ok(diff(&a, &b, region_m))
}

/// Human text of a diff.
pub fn render_diff(d: &MapDiff) -> String {
    let mut out = format!(
        "version {} ({} points) → {} ({} points): {} added, {} re-described, {} retired{}\n",
        d.from_version,
        d.from_points,
        d.to_version,
        d.to_points,
        d.added,
        d.redescribed,
        d.retired,
        if d.moved > 0 {
            format!(", {} moved", d.moved)
        } else {
            String::new()
        }
    );
    if !d.regions.is_empty() {
        out.push_str(&format!(
            "{:>18} {:>7} {:>12} {:>8}\n",
            format!("region ({} m)", d.region_m),
            "added",
            "re-described",
            "retired"
        ));
        for r in &d.regions {
            out.push_str(&format!(
                "{:>18} {:>7} {:>12} {:>8}\n",
                format!("x {:.0}, y {:.0}", r.x_m, r.y_m),
                r.added,
                r.redescribed,
                r.retired
            ));
        }
    }
    out
}

/// What `evsbox map refresh` did.
#[derive(Debug, Clone, Serialize)]
pub struct RefreshOutcome {
    /// The version refreshed.
    pub parent: u64,
    /// The new version, when anything changed and it was not a dry run.
    pub version: Option<VersionEntry>,
    /// What the refresh found.
    pub report: RefreshReport,
    /// Observation files past the retention limit, deleted.
    pub expired: usize,
    /// Observation files that could not be read (named, skipped).
    pub unreadable: Vec<String>,
    /// Observations with another kind of descriptors than the map's, skipped.
    pub other_kind: usize,
}

/// `evsbox map refresh`: the observations under `observations` (within `retention_days`;
/// older files are deleted unless `dry_run`; the newest `max_observations` of them) refresh
/// the store's current version into a new one, made current. Nothing is written when nothing
/// changes.
pub fn refresh_store(
    store: &Path,
    observations: &Path,
    retention_days: f64,
    max_observations: usize,
    settings: &RefreshSettings,
    dry_run: bool,
) -> anyhow::Result<RefreshOutcome> {
    if !(retention_days.is_finite() && retention_days > 0.0) {
        bail!("--retention-days {retention_days}: expected a number of days above 0");
    }
    let store = MapStore::at(store);
    let parent = store.current()?;
    let map = store.open(parent)?.to_model()?;
    let (listed, mut bad) = observation::list_dir(observations)
        .with_context(|| format!("reading observations in {}", observations.display()))?;
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let oldest = now.saturating_sub((retention_days * 86_400.0) as u64);
    let (mut expired, mut other_kind) = (0, 0);
    let mut chosen = Vec::new();
    for (path, header) in listed {
        if header.taken_unix_s < oldest {
            expired += 1;
            if !dry_run {
                let _ = std::fs::remove_file(&path);
            }
            continue;
        }
        // An observation of another feature kind was made against an earlier map (the box
        // changed backend): it cannot be compared with this one.
        if map.descriptor_kind.map(|k| k.name()) != Some(header.descriptor_kind.as_str()) {
            other_kind += 1;
            continue;
        }
        chosen.push((header.taken_unix_s, path));
    }
    // The newest first, at most max_observations of them, chosen by their headers before any
    // is read whole: what a refresh holds in memory stays bounded however many devices a
    // venue has (each has a quota, `[optimizer] observations_per_device`).
    chosen.sort_by(|a, b| b.cmp(a));
    let over = chosen.len().saturating_sub(max_observations);
    chosen.truncate(max_observations);
    let mut kept = Vec::with_capacity(chosen.len());
    for (_, path) in &chosen {
        match observation::read(path) {
            Ok(stored) => kept.push(stored.observation),
            Err(e) => bad.push(e),
        }
    }
    eprintln!(
        "refreshing map version {parent} ({} points) from {} observations{}",
        map.points.len(),
        kept.len(),
        if over > 0 {
            format!(" (the newest; {over} older ones wait for the next refresh or expire)")
        } else {
            String::new()
        }
    );
    let mut progress = crate::progress::Progress::new("evsbox map refresh");
    let (next, report) = refresh_with(&map, &kept, settings, &mut |stage, done, total| {
        progress.update_stage(stage, done, total)
    })?;
    progress.finish();
    let changed = report.added + report.redescribed + report.retired + report.evicted > 0;
    if !dry_run {
        let flagged: Vec<FlaggedContributor> = report
            .contributors
            .iter()
            .filter(|c| c.flagged)
            .map(|c| FlaggedContributor {
                contributor: c.contributor.clone(),
                flagged_unix_s: now,
                observations: c.observations,
                looks: c.looks,
                matched: c.matched,
            })
            .collect();
        store.set_flagged(&flagged)?;
    }
    let version = if changed && !dry_run {
        Some(store.add(&next, Some(parent), Origin::Refresh, &report.summary())?)
    } else {
        None
    };
    Ok(RefreshOutcome {
        parent,
        version,
        report,
        expired,
        unreadable: bad.iter().map(|e| e.to_string()).collect(),
        other_kind,
    })
}

/// Human text of a refresh.
pub fn render_refresh(o: &RefreshOutcome) -> String {
    let mut out = format!("{}\n", o.report.summary());
    for c in &o.report.contributors {
        out.push_str(&format!(
            "  {:<24} {:>5} observations, {:>6} of {:>6} looks matched{}\n",
            c.contributor,
            c.observations,
            c.matched,
            c.looks,
            if c.flagged {
                "  FLAGGED: its views do not agree with the map; left out"
            } else {
                ""
            }
        ));
    }
    for e in &o.unreadable {
        out.push_str(&format!("  skipped: {e}\n"));
    }
    if o.other_kind > 0 {
        out.push_str(&format!(
            "  {} observations of another descriptor kind than the map's skipped\n",
            o.other_kind
        ));
    }
    if o.expired > 0 {
        out.push_str(&format!(
            "  {} observations past the retention limit removed\n",
            o.expired
        ));
    }
    match &o.version {
        Some(v) => out.push_str(&format!(
            "map version {} written and made current (from {}); `evsbox map rollback {}` undoes it\n",
            v.version, o.parent, o.parent
        )),
        None => out.push_str(&format!(
            "no new version: version {} stays current\n",
            o.parent
        )),
    }
    out
}

/// The store a `[mapserver] static_map` path names, when it is a store directory.
pub fn store_of(path: &Path) -> Option<PathBuf> {
    MapStore::is_store(path).then(|| path.to_path_buf())
}

/// What `evsbox status` says of a lifelong map store.
#[derive(Debug, Clone, Serialize)]
pub struct StoreSummary {
    /// The store.
    pub store: PathBuf,
    /// The version served.
    pub current: u64,
    /// Versions held.
    pub versions: usize,
    /// When the newest refresh made a version, seconds since the Unix epoch.
    pub last_refresh_unix_s: Option<u64>,
    /// Devices the last refresh left out.
    pub flagged: Vec<FlaggedContributor>,
}

/// The summary of the store at `dir`.
pub fn summary(dir: &Path) -> anyhow::Result<StoreSummary> {
    let store = MapStore::at(dir);
    let versions = store.versions()?;
    Ok(StoreSummary {
        store: dir.to_path_buf(),
        current: store.current()?,
        versions: versions.len(),
        last_refresh_unix_s: versions
            .iter()
            .filter(|v| v.origin == Origin::Refresh)
            .map(|v| v.created_unix_s)
            .max(),
        flagged: store.flagged()?,
    })
}

/// One paragraph for `evsbox status`.
pub fn render_summary(s: &StoreSummary) -> String {
    let mut out = format!(
        "lifelong map: version {} of {} held in {}; {}\n",
        s.current,
        s.versions,
        s.store.display(),
        match s.last_refresh_unix_s {
            Some(t) => format!("last refresh {} UTC", utc(t)),
            None => "never refreshed".into(),
        }
    );
    for f in &s.flagged {
        out.push_str(&format!(
            "  FLAGGED device {}: {} of {} looks at the map matched in its {} observations (left out of the refresh since {} UTC; `evsbox token revoke {}` if it is not yours)\n",
            f.contributor,
            f.matched,
            f.looks,
            f.observations,
            utc(f.flagged_unix_s),
            f.contributor
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unix_seconds_read_as_utc_dates() {
        assert_eq!(utc(0), "1970-01-01 00:00:00");
        assert_eq!(utc(951_782_400), "2000-02-29 00:00:00");
        assert_eq!(utc(1_798_115_405), "2026-12-24 12:30:05");
    }
}

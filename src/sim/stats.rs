//! Summary statistics of a data set, read back from disk.
//!
//! Counting changed pixels from the mask PNGs (not from the manifest) checks what was actually written, so
//! `--stats` doubles as a sanity check of an existing data set.

use super::changes::ChangeKind;
use super::dataset::{Dataset, RunKind};
use super::domains::Domain;
use anyhow::Result;
use rayon::prelude::*;
use std::fmt::Write;

/// Statistics of one domain.
#[derive(Debug, Clone, PartialEq)]
pub struct DomainStats {
    /// The domain.
    pub domain: Domain,
    /// Reference runs and their frames.
    pub reference: (usize, usize),
    /// Live runs and their frames.
    pub live: (usize, usize),
    /// Changed pixels over all live pixels.
    pub changed_fraction: f64,
    /// Fraction of live frames with at least one changed pixel.
    pub frames_with_change: f64,
    /// Number of appeared, removed and moved objects.
    pub kinds: [usize; 3],
    /// Largest extent of each changed object, metres, sorted.
    pub sizes_m: Vec<f32>,
}

/// Computes per-domain statistics, decoding every mask.
pub fn compute(ds: &Dataset) -> Result<Vec<DomainStats>> {
    let px = ds.manifest.camera.intrinsics.width as u64 * ds.manifest.camera.intrinsics.height as u64;
    ds.manifest
        .domains
        .iter()
        .map(|d| {
            let count = |kind| {
                let runs: Vec<_> = d.runs.iter().filter(|r| r.kind == kind).collect();
                (runs.len(), runs.iter().map(|r| r.frames.len()).sum::<usize>())
            };
            let live: Vec<_> = d.runs.iter().filter(|r| r.kind == RunKind::Live).flat_map(|r| &r.frames).collect();
            let changed = live
                .par_iter()
                .map(|f| Ok(ds.mask(f)?.map_or(0, |m| m.as_raw().iter().filter(|&&v| v != 0).count() as u64)))
                .collect::<Result<Vec<u64>>>()?;
            let mut kinds = [0; 3];
            let mut sizes_m = Vec::new();
            for c in d.runs.iter().flat_map(|r| &r.changes) {
                kinds[match c.kind {
                    ChangeKind::Appeared => 0,
                    ChangeKind::Removed => 1,
                    ChangeKind::Moved => 2,
                }] += 1;
                sizes_m.push(c.size_m.iter().copied().fold(0.0, f32::max));
            }
            sizes_m.sort_by(f32::total_cmp);
            let n = live.len().max(1) as f64;
            Ok(DomainStats {
                domain: d.domain,
                reference: count(RunKind::Reference),
                live: count(RunKind::Live),
                changed_fraction: changed.iter().sum::<u64>() as f64 / (n * px as f64),
                frames_with_change: changed.iter().filter(|&&c| c > 0).count() as f64 / n,
                kinds,
                sizes_m,
            })
        })
        .collect()
}

/// Formats statistics as a plain-text report.
pub fn report(stats: &[DomainStats]) -> String {
    let mut s = String::new();
    for d in stats {
        let _ = writeln!(s, "{}:", d.domain.name());
        let _ = writeln!(s, "  reference: {} runs, {} frames", d.reference.0, d.reference.1);
        let _ = writeln!(s, "  live:      {} runs, {} frames", d.live.0, d.live.1);
        let _ = writeln!(
            s,
            "  changed pixels: {:.3}% of live pixels; {:.1}% of live frames show a change",
            100.0 * d.changed_fraction,
            100.0 * d.frames_with_change
        );
        let _ = writeln!(
            s,
            "  changes: {} ({} appeared, {} removed, {} moved)",
            d.sizes_m.len(),
            d.kinds[0],
            d.kinds[1],
            d.kinds[2]
        );
        if let (Some(lo), Some(hi)) = (d.sizes_m.first(), d.sizes_m.last()) {
            let med = d.sizes_m[d.sizes_m.len() / 2];
            let bins = [0.0, 0.1, 0.2, 0.3, f32::INFINITY];
            let hist: Vec<String> = bins
                .windows(2)
                .map(|b| {
                    let n = d.sizes_m.iter().filter(|&&x| x >= b[0] && x < b[1]).count();
                    format!("{n}")
                })
                .collect();
            let _ = writeln!(
                s,
                "  object size (largest extent): min {:.0} cm, median {:.0} cm, max {:.0} cm; \
                 <10/10-20/20-30/>30 cm: {}",
                100.0 * lo,
                100.0 * med,
                100.0 * hi,
                hist.join("/")
            );
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::config::Preset;
    use crate::sim::generate::generate;

    #[test]
    fn stats_count_what_was_written() {
        let dir = std::env::temp_dir().join(format!("changedet-sim-stats-{}", std::process::id()));
        let cfg = Preset::Tiny.config();
        let m = generate(&dir, &cfg, "tiny", 3, &[Domain::Flooring, Domain::Hallway]).unwrap();
        let stats = compute(&Dataset::load(&dir).unwrap()).unwrap();
        assert_eq!(stats.len(), 2);
        for (s, d) in stats.iter().zip(&m.domains) {
            assert_eq!(s.live, (cfg.live_runs, cfg.live_runs * cfg.live_frames));
            let changed: u64 = d.runs.iter().flat_map(|r| &r.frames).filter_map(|f| f.changed_pixels).sum();
            let px = (cfg.width * cfg.height) as f64 * s.live.1 as f64;
            assert!((s.changed_fraction - changed as f64 / px).abs() < 1e-12);
            assert!(s.sizes_m.iter().all(|&x| (0.05..=0.30).contains(&x)), "{:?}", s.sizes_m);
        }
        assert!(report(&stats).contains("hallway:"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

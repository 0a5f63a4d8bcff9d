//! The pairing rule (paper §III-A, DESIGN §2 stage 0).
//!
//! A live frame is paired with the nearest reference whose yaw differs by less
//! than `max_yaw_deg`; if there is none, with the nearest reference regardless
//! of that threshold (the paper's fallback). Two gates refuse pairs that cannot
//! overlap: the position must be within `max_distance_m` and, for the fallback,
//! the yaw within `max_yaw_gate_deg`. Decision: the fallback takes the nearest
//! reference *that passes the yaw gate* rather than refusing when the very
//! nearest faces away, because a robot passing the same spot in the opposite
//! direction must not hide a usable reference a few centimetres further off.

use crate::domain::{Invalid, Pose, ReferenceId, angle_difference};

use super::SiteMap;

/// Largest accepted half-length T of a reference sequence.
pub const MAX_SEQUENCE_HALF_LENGTH: u32 = 100;
/// Largest accepted `max_distance_m`.
pub const MAX_PAIRING_DISTANCE_M: f64 = 1000.0;

/// The tunables of pairing; configured per server, overridable per request.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct PairingParams {
    /// Yaw difference (degrees) below which a reference is preferred.
    pub max_yaw_deg: f64,
    /// Farthest usable reference, metres.
    pub max_distance_m: f64,
    /// Largest yaw difference (degrees) of a fallback reference.
    pub max_yaw_gate_deg: f64,
    /// T: the sequence is the matched frame's run neighbours `index-T ..= index+T`.
    pub sequence_half_length: u32,
}

impl PairingParams {
    /// Checks that every value is finite and in range; `prefix` names the
    /// fields in errors (`pairing.` for configuration, `options.` for requests).
    pub fn validate(&self, prefix: &str) -> Result<(), Invalid> {
        let angle_fields = [("max_yaw_deg", self.max_yaw_deg), ("max_yaw_gate_deg", self.max_yaw_gate_deg)];
        for (name, value) in angle_fields {
            if !(value.is_finite() && (0.0..=180.0).contains(&value)) {
                return Err(Invalid::new(
                    format!("{prefix}{name}"),
                    format!("must be degrees in [0, 180], got {value}"),
                ));
            }
        }
        if !(self.max_distance_m.is_finite()
            && self.max_distance_m > 0.0
            && self.max_distance_m <= MAX_PAIRING_DISTANCE_M)
        {
            return Err(Invalid::new(
                format!("{prefix}max_distance_m"),
                format!("must be metres in (0, {MAX_PAIRING_DISTANCE_M}], got {}", self.max_distance_m),
            ));
        }
        if self.sequence_half_length > MAX_SEQUENCE_HALF_LENGTH {
            return Err(Invalid::new(
                format!("{prefix}sequence_half_length"),
                format!("must be at most {MAX_SEQUENCE_HALF_LENGTH}, got {}", self.sequence_half_length),
            ));
        }
        Ok(())
    }
}

impl Default for PairingParams {
    fn default() -> Self {
        Self { max_yaw_deg: 1.0, max_distance_m: 1.0, max_yaw_gate_deg: 30.0, sequence_half_length: 10 }
    }
}

/// Which branch of the rule chose the reference.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PairingRule {
    /// Nearest among references within `max_yaw_deg`.
    Yaw,
    /// Nearest within the yaw gate, none being within `max_yaw_deg`.
    Nearest,
}

impl PairingRule {
    /// The name used by the API.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Yaw => "yaw",
            Self::Nearest => "nearest",
        }
    }
}

/// The answer of the index: the matched reference and its sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct Pairing {
    /// The matched reference.
    pub matched: ReferenceId,
    /// The branch of the rule that matched.
    pub rule: PairingRule,
    /// The matched frame and its run neighbours, in index order.
    pub sequence: Vec<ReferenceId>,
}

/// Why no reference could be paired.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairingError {
    /// Distance (m) and yaw difference (degrees) of the nearest reference of
    /// the site, if the site has any.
    pub nearest: Option<(f64, f64)>,
}

impl SiteMap {
    /// Applies the pairing rule to a live pose.
    pub fn pair(&self, live: &Pose, params: &PairingParams) -> Result<Pairing, PairingError> {
        let max_d2 = params.max_distance_m * params.max_distance_m;
        let strict = params.max_yaw_deg.to_radians();
        let gate = params.max_yaw_gate_deg.to_radians();
        let mut nearest = None;
        let mut fallback = None;
        let mut chosen = None;
        for (entry, _, d2) in self.nearest(live.x, live.y) {
            let yaw_difference = angle_difference(entry.yaw, live.yaw);
            nearest.get_or_insert((d2.sqrt(), yaw_difference.to_degrees()));
            if d2 > max_d2 {
                break;
            }
            if yaw_difference < strict {
                chosen = Some((entry, PairingRule::Yaw));
                break;
            }
            if fallback.is_none() && yaw_difference <= gate {
                fallback = Some((entry, PairingRule::Nearest));
            }
        }
        let (entry, rule) = chosen.or(fallback).ok_or(PairingError { nearest })?;
        let t = u64::from(params.sequence_half_length);
        let sequence = self
            .run_frames(entry.run, entry.index.saturating_sub(t), entry.index.saturating_add(t))
            .iter()
            .map(|(_, id)| *id)
            .collect();
        Ok(Pairing { matched: entry.id, rule, sequence })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::RunId;
    use proptest::prelude::*;
    use std::f64::consts::PI;

    fn site(frames: &[(&str, u64, f64, f64, f64)]) -> (SiteMap, Vec<ReferenceId>) {
        let ids: Vec<ReferenceId> = frames.iter().map(|_| ReferenceId::new_v4()).collect();
        let map = SiteMap::bulk(frames.iter().zip(&ids).map(|((run, index, x, y, yaw), id)| {
            (*id, RunId::parse(run).unwrap(), *index, Pose::new(*x, *y, *yaw).unwrap())
        }));
        (map, ids)
    }

    fn live(x: f64, y: f64, yaw_deg: f64) -> Pose {
        Pose::new(x, y, yaw_deg.to_radians()).unwrap()
    }

    #[test]
    fn prefers_a_farther_reference_within_max_yaw() {
        let (map, ids) = site(&[("a", 0, 0.0, 0.0, 0.5f64.to_radians() + 0.3), ("b", 0, 0.5, 0.0, 0.0)]);
        let p = map.pair(&live(0.0, 0.0, 0.5), &PairingParams::default()).unwrap();
        assert_eq!((p.matched, p.rule), (ids[1], PairingRule::Yaw));
    }

    #[test]
    fn falls_back_to_nearest_within_the_gate() {
        let (map, ids) = site(&[("a", 0, 0.1, 0.0, 10f64.to_radians()), ("b", 0, 0.3, 0.0, 20f64.to_radians())]);
        let p = map.pair(&live(0.0, 0.0, 0.0), &PairingParams::default()).unwrap();
        assert_eq!((p.matched, p.rule), (ids[0], PairingRule::Nearest));
    }

    #[test]
    fn skips_a_nearer_reference_facing_away() {
        let (map, ids) = site(&[("a", 0, 0.05, 0.0, PI), ("b", 0, 0.4, 0.0, 5f64.to_radians())]);
        let p = map.pair(&live(0.0, 0.0, 0.0), &PairingParams::default()).unwrap();
        assert_eq!((p.matched, p.rule), (ids[1], PairingRule::Nearest));
    }

    #[test]
    fn yaw_wraps_around_at_pi() {
        let (map, ids) = site(&[("a", 0, 0.0, 0.0, 179.8f64.to_radians()), ("b", 0, 0.2, 0.0, 90f64.to_radians())]);
        let p = map.pair(&live(0.3, 0.0, -179.9), &PairingParams::default()).unwrap();
        assert_eq!((p.matched, p.rule), (ids[0], PairingRule::Yaw));
    }

    #[test]
    fn refuses_beyond_distance_or_gate_and_reports_the_nearest() {
        let (map, _) = site(&[("a", 0, 3.0, 4.0, 0.0)]);
        let err = map.pair(&live(0.0, 0.0, 0.0), &PairingParams::default()).unwrap_err();
        let (distance, yaw) = err.nearest.unwrap();
        assert!((distance - 5.0).abs() < 1e-9 && yaw.abs() < 1e-9);
        let (map, _) = site(&[("a", 0, 0.1, 0.0, 90f64.to_radians())]);
        let err = map.pair(&live(0.0, 0.0, 0.0), &PairingParams::default()).unwrap_err();
        assert!((err.nearest.unwrap().1 - 90.0).abs() < 1e-9);
        let empty = SiteMap::default();
        assert_eq!(empty.pair(&live(0.0, 0.0, 0.0), &PairingParams::default()).unwrap_err().nearest, None);
    }

    #[test]
    fn sequence_is_clipped_at_run_ends_and_stays_in_the_run() {
        let mut frames: Vec<(&str, u64, f64, f64, f64)> = (0..30).map(|i| ("a", i, i as f64 * 0.2, 0.0, 0.0)).collect();
        frames.extend((0..30).map(|i| ("b", i, i as f64 * 0.2, 0.05, 0.0)));
        let (map, ids) = site(&frames);
        let params = PairingParams::default();
        let start = map.pair(&live(0.0, -0.01, 0.0), &params).unwrap();
        assert_eq!(start.matched, ids[0]);
        assert_eq!(start.sequence, ids[0..=10].to_vec());
        let end = map.pair(&live(29.0 * 0.2, -0.01, 0.0), &params).unwrap();
        assert_eq!(end.sequence, ids[19..30].to_vec());
        let t1 = map.pair(&live(2.0, -0.01, 0.0), &PairingParams { sequence_half_length: 1, ..params }).unwrap();
        assert_eq!(t1.sequence, ids[9..=11].to_vec());
    }

    #[test]
    fn validation_names_the_field() {
        let bad = PairingParams { max_distance_m: f64::NAN, ..Default::default() };
        assert_eq!(bad.validate("options.").unwrap_err().field, "options.max_distance_m");
        let bad = PairingParams { max_yaw_deg: 200.0, ..Default::default() };
        assert_eq!(bad.validate("pairing.").unwrap_err().field, "pairing.max_yaw_deg");
        let bad = PairingParams { sequence_half_length: 101, ..Default::default() };
        assert!(bad.validate("").is_err());
    }

    proptest! {
        /// The matched reference is the nearest of those that satisfy the
        /// branch that matched, checked against a brute-force scan.
        #[test]
        fn agrees_with_brute_force(
            refs in prop::collection::vec((-3.0f64..3.0, -3.0f64..3.0, -PI..PI), 1..60),
            lx in -3.0f64..3.0, ly in -3.0f64..3.0, lyaw in -PI..PI,
        ) {
            let frames: Vec<(&str, u64, f64, f64, f64)> =
                refs.iter().enumerate().map(|(i, (x, y, yaw))| ("a", i as u64, *x, *y, *yaw)).collect();
            let (map, ids) = site(&frames);
            let params = PairingParams { max_yaw_deg: 20.0, max_distance_m: 2.0, ..Default::default() };
            let pose = Pose::new(lx, ly, lyaw).unwrap();
            let candidates = |limit_deg: f64| {
                refs.iter().enumerate()
                    .map(|(i, (x, y, yaw))| (i, (x - lx).hypot(y - ly), angle_difference(*yaw, lyaw).to_degrees()))
                    .filter(|(_, d, dy)| *d <= 2.0 && *dy < limit_deg)
                    .min_by(|a, b| a.1.total_cmp(&b.1))
            };
            let expected = candidates(20.0).map(|c| (c, PairingRule::Yaw))
                .or_else(|| candidates(30.0 + 1e-9).map(|c| (c, PairingRule::Nearest)));
            match (map.pair(&pose, &params), expected) {
                (Ok(p), Some(((i, d, _), rule))) => {
                    prop_assert_eq!(p.rule, rule);
                    let got = ids.iter().position(|id| *id == p.matched).unwrap();
                    let (gx, gy, _) = refs[got];
                    prop_assert!(((gx - lx).hypot(gy - ly) - d).abs() < 1e-9, "matched {} expected {}", got, i);
                }
                (Err(_), None) => {}
                (got, want) => prop_assert!(false, "got {:?}, expected {:?}", got, want),
            }
        }
    }
}

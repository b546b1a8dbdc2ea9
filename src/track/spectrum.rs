//! Published track irregularity spectra.
//!
//! **Unit convention (one for the whole crate):** every PSD is returned
//! one-sided, in mm^2/(rad/m), as a function of the spatial angular frequency
//! Omega in rad/m (Omega = 2 pi / wavelength), so that the variance in mm^2
//! over a wavelength band is the integral of `psd` over the matching Omega
//! interval. Cross level is the height difference `vert_left - vert_right` in
//! mm and gauge the deviation `lat_left - lat_right` in mm (DESIGN.md,
//! "Definitions"), vertical profile and alignment the means of the two rails.
//! Tables given in other units (cm^2, m^2, rad^2, cycles/m) are converted here.

use std::fmt;
use std::str::FromStr;

use std::f64::consts::PI;

use serde::{Deserialize, Serialize};

use super::TrackError;

/// The irregularity a spectrum describes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Param {
    /// Longitudinal level, mean of the two rails' vertical positions.
    VerticalProfile,
    /// Mean of the two rails' lateral positions.
    Alignment,
    /// Height difference left minus right.
    CrossLevel,
    /// Gauge deviation left minus right.
    Gauge,
}

impl Param {
    pub const ALL: [Param; 4] = [
        Param::VerticalProfile,
        Param::Alignment,
        Param::CrossLevel,
        Param::Gauge,
    ];
}

/// A track spectrum selectable on the command line (DESIGN.md: SPEC names);
/// scenario files use the same names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Spectrum {
    #[serde(rename = "fra1")]
    Fra1,
    #[serde(rename = "fra2")]
    Fra2,
    #[serde(rename = "fra3")]
    Fra3,
    #[serde(rename = "fra4")]
    Fra4,
    #[serde(rename = "fra5")]
    Fra5,
    #[serde(rename = "fra6")]
    Fra6,
    #[serde(rename = "erri-low")]
    ErriLow,
    #[serde(rename = "erri-high")]
    ErriHigh,
    #[serde(rename = "china-hsr")]
    ChinaHsr,
}

impl Spectrum {
    pub const ALL: [Spectrum; 9] = [
        Spectrum::Fra1,
        Spectrum::Fra2,
        Spectrum::Fra3,
        Spectrum::Fra4,
        Spectrum::Fra5,
        Spectrum::Fra6,
        Spectrum::ErriLow,
        Spectrum::ErriHigh,
        Spectrum::ChinaHsr,
    ];

    /// The command-line name (`fra4`, `erri-low`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Spectrum::Fra1 => "fra1",
            Spectrum::Fra2 => "fra2",
            Spectrum::Fra3 => "fra3",
            Spectrum::Fra4 => "fra4",
            Spectrum::Fra5 => "fra5",
            Spectrum::Fra6 => "fra6",
            Spectrum::ErriLow => "erri-low",
            Spectrum::ErriHigh => "erri-high",
            Spectrum::ChinaHsr => "china-hsr",
        }
    }

    /// One-sided PSD in mm^2/(rad/m) at `omega` rad/m (module convention);
    /// zero for `omega <= 0` or non-finite.
    pub fn psd(&self, param: Param, omega: f64) -> f64 {
        if !(omega > 0.0 && omega.is_finite()) {
            return 0.0;
        }
        match *self {
            Spectrum::Fra1 => fra_psd(0, param, omega),
            Spectrum::Fra2 => fra_psd(1, param, omega),
            Spectrum::Fra3 => fra_psd(2, param, omega),
            Spectrum::Fra4 => fra_psd(3, param, omega),
            Spectrum::Fra5 => fra_psd(4, param, omega),
            Spectrum::Fra6 => fra_psd(5, param, omega),
            Spectrum::ErriLow => erri_psd(&ERRI_LOW, param, omega),
            Spectrum::ErriHigh => erri_psd(&ERRI_HIGH, param, omega),
            Spectrum::ChinaHsr => china_psd(param, omega),
        }
    }

    /// Variance in mm^2 of `param` over wavelengths `[wavelength_min_m,
    /// wavelength_max_m]`: the integral of `psd` by composite Gauss-Legendre
    /// quadrature in ln(Omega), where the steep spectra are smooth.
    pub fn variance(&self, param: Param, wavelength_min_m: f64, wavelength_max_m: f64) -> f64 {
        let (a, b) = (2.0 * PI / wavelength_max_m, 2.0 * PI / wavelength_min_m);
        if !(a > 0.0 && b > a && b.is_finite()) {
            return 0.0;
        }
        let (ua, ub) = (a.ln(), b.ln());
        let panels = 2000;
        let h = (ub - ua) / panels as f64;
        (0..panels)
            .map(|i| {
                let lo = ua + h * i as f64;
                gauss_legendre(lo, lo + h, |u| {
                    let om = u.exp();
                    self.psd(param, om) * om
                })
            })
            .sum()
    }
}

impl fmt::Display for Spectrum {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Spectrum {
    type Err = TrackError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let wanted = s.trim().to_ascii_lowercase();
        Spectrum::ALL
            .into_iter()
            .find(|sp| sp.name() == wanted)
            .ok_or_else(|| TrackError::UnknownSpectrum {
                name: s.to_string(),
                valid: Spectrum::ALL.map(Spectrum::name).join(", "),
            })
    }
}

/// 5-point Gauss-Legendre rule on `[a, b]`; exact for polynomials of degree 9.
pub(crate) fn gauss_legendre(a: f64, b: f64, f: impl Fn(f64) -> f64) -> f64 {
    const NODES: [(f64, f64); 5] = [
        (0.0, 0.568_888_888_888_888_9),
        (-0.538_469_310_105_683_1, 0.478_628_670_499_366_5),
        (0.538_469_310_105_683_1, 0.478_628_670_499_366_5),
        (-0.906_179_845_938_664, 0.236_926_885_056_189_1),
        (0.906_179_845_938_664, 0.236_926_885_056_189_1),
    ];
    let (mid, half) = (0.5 * (a + b), 0.5 * (b - a));
    half * NODES.iter().map(|&(x, w)| w * f(mid + half * x)).sum::<f64>()
}

// ---------------------------------------------------------------- FRA

/// FRA track classes 1-6, Hamid & Yang (1981), "Analytical description of
/// track-geometry variations", Transportation Research Record 838, pp. 19-26;
/// table as reproduced in Garg & Dukkipati (1984), "Dynamics of Railway
/// Vehicle Systems", and collected in /work/shared/DOMAIN.md.
/// Per class: (A_v, A_a) in cm^2 rad/m and Omega_s in rad/m.
/// (DOMAIN.md flags A_a and Omega_s of classes 1-5 as not yet checked
/// against the primary source.)
const FRA_TABLE: [(f64, f64, f64); 6] = [
    (1.2107, 3.3634, 0.6046),
    (1.0181, 1.2107, 0.9308),
    (0.6816, 0.4128, 0.8520),
    (0.5376, 0.3027, 1.1312),
    (0.2095, 0.0762, 0.8209),
    (0.0339, 0.0339, 0.4380),
];
/// Omega_c, rad/m, and the safety factor k of the same source.
const FRA_OMEGA_C: f64 = 0.8245;
const FRA_K: f64 = 0.25;
const CM2_TO_MM2: f64 = 100.0;

/// FRA forms (S in cm^2/(rad/m), one-sided in Omega per DOMAIN.md):
/// profile/alignment k A Oc^2 / (O^2 (O^2 + Oc^2)),
/// cross level and gauge 4 k A_v Oc^2 / ((O^2 + Oc^2)(O^2 + Os^2)).
fn fra_psd(class: usize, param: Param, om: f64) -> f64 {
    let (av, aa, os) = FRA_TABLE[class];
    let (oc2, o2) = (FRA_OMEGA_C * FRA_OMEGA_C, om * om);
    let s_cm2 = match param {
        Param::VerticalProfile => FRA_K * av * oc2 / (o2 * (o2 + oc2)),
        Param::Alignment => FRA_K * aa * oc2 / (o2 * (o2 + oc2)),
        Param::CrossLevel | Param::Gauge => 4.0 * FRA_K * av * oc2 / ((o2 + oc2) * (o2 + os * os)),
    };
    s_cm2 * CM2_TO_MM2
}

// ---------------------------------------------------------------- ERRI

/// ERRI B176 (ORE) "German" spectra, low and high interference: ERRI
/// Committee B176, "Bogies with steered or steering wheelsets", Report 1
/// (RP1), Utrecht 1989, and ERRI B176/DT 290 (1993); values as collected in
/// /work/shared/DOMAIN.md. A_v, A_a, A_g in m^2 rad/m.
struct Erri {
    av: f64,
    aa: f64,
    ag: f64,
}
const ERRI_LOW: Erri = Erri {
    av: 4.032e-7,
    aa: 2.119e-7,
    ag: 5.32e-8,
};
const ERRI_HIGH: Erri = Erri {
    av: 1.080e-6,
    aa: 6.125e-7,
    ag: 1.032e-7,
};
/// Omega_c, Omega_r, Omega_s in rad/m; b = half the distance between the
/// contact points, m (same source).
const ERRI_OC: f64 = 0.8246;
const ERRI_OR: f64 = 0.0206;
const ERRI_OS: f64 = 0.4380;
const ERRI_B: f64 = 0.75;
const M2_TO_MM2: f64 = 1e6;

/// ERRI forms (S in m^2/(rad/m), treated as one-sided in Omega):
/// vertical/alignment A Oc^2 / ((O^2 + Or^2)(O^2 + Oc^2));
/// cross level as an angle (A_v / b^2) Oc^2 O^2 / ((O^2+Or^2)(O^2+Oc^2)(O^2+Os^2)),
/// turned into a height difference 2 b * angle (so a factor 4 b^2);
/// gauge A_g Oc^2 O^2 / ((O^2+Or^2)(O^2+Oc^2)(O^2+Os^2)).
fn erri_psd(t: &Erri, param: Param, om: f64) -> f64 {
    let o2 = om * om;
    let (oc2, or2, os2) = (ERRI_OC * ERRI_OC, ERRI_OR * ERRI_OR, ERRI_OS * ERRI_OS);
    let base = oc2 / ((o2 + or2) * (o2 + oc2));
    let s_m2 = match param {
        Param::VerticalProfile => t.av * base,
        Param::Alignment => t.aa * base,
        Param::CrossLevel => {
            let angle = (t.av / (ERRI_B * ERRI_B)) * base * o2 / (o2 + os2);
            4.0 * ERRI_B * ERRI_B * angle
        }
        Param::Gauge => t.ag * base * o2 / (o2 + os2),
    };
    s_m2 * M2_TO_MM2
}

// ---------------------------------------------------------------- China

/// One parameter of TB/T 3352-2014 ("PSD of ballastless track irregularities
/// of high-speed railway", National Railway Administration of China, 2014):
/// S(f) = A / f^n in mm^2/(1/m), f in 1/m, piecewise between breakpoints.
/// Values as collected in /work/shared/DOMAIN.md; the standard states them for
/// wavelengths of about 2-200 m, and outside that range the end pieces are
/// extrapolated. The pieces join to within 0.4 % (checked in the tests).
struct ChinaPiecewise {
    breaks: &'static [f64],
    a: &'static [f64],
    n: &'static [f64],
}
const CHINA_VERTICAL: ChinaPiecewise = ChinaPiecewise {
    breaks: &[0.0187, 0.0474, 0.1533],
    a: &[1.0544e-5, 3.5588e-3, 1.9784e-2, 3.9488e-4],
    n: &[3.3891, 1.9271, 1.3643, 3.4516],
};
const CHINA_ALIGNMENT: ChinaPiecewise = ChinaPiecewise {
    breaks: &[0.045, 0.1234],
    a: &[3.9513e-3, 1.1047e-2, 7.5633e-4],
    n: &[1.867, 1.5354, 2.8171],
};
const CHINA_CROSS_LEVEL: ChinaPiecewise = ChinaPiecewise {
    breaks: &[0.0258, 0.1163],
    a: &[3.6148e-3, 4.3685e-2, 4.5867e-3],
    n: &[1.7278, 1.0461, 2.0939],
};
const CHINA_GAUGE: ChinaPiecewise = ChinaPiecewise {
    breaks: &[0.1090, 0.2938],
    a: &[5.4978e-2, 5.0701e-3, 1.8778e-4],
    n: &[0.8282, 1.9037, 4.5948],
};

fn china_table(param: Param) -> &'static ChinaPiecewise {
    match param {
        Param::VerticalProfile => &CHINA_VERTICAL,
        Param::Alignment => &CHINA_ALIGNMENT,
        Param::CrossLevel => &CHINA_CROSS_LEVEL,
        Param::Gauge => &CHINA_GAUGE,
    }
}

/// PSD in mm^2/(1/m) at spatial frequency `f` in 1/m (the standard's own form).
fn china_psd_f(param: Param, f: f64) -> f64 {
    let t = china_table(param);
    let piece = t.breaks.iter().take_while(|&&b| f >= b).count();
    t.a[piece] / f.powf(t.n[piece])
}

/// S_Omega(Omega) = S_f(Omega / 2 pi) / (2 pi), which keeps the variance.
fn china_psd(param: Param, om: f64) -> f64 {
    china_psd_f(param, om / (2.0 * PI)) / (2.0 * PI)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn omega(wavelength: f64) -> f64 {
        2.0 * PI / wavelength
    }

    #[test]
    fn names_round_trip_and_unknown_name_lists_valid_ones() {
        for sp in Spectrum::ALL {
            let parsed: Spectrum = sp.to_string().parse().expect("own name parses");
            assert_eq!(parsed, sp);
        }
        assert_eq!("FRA4".parse::<Spectrum>().ok(), Some(Spectrum::Fra4));
        let err = "fra7".parse::<Spectrum>().expect_err("fra7 is not a spectrum");
        let msg = err.to_string();
        assert!(msg.contains("fra7"), "{msg}");
        for name in [
            "fra1",
            "fra2",
            "fra3",
            "fra4",
            "fra5",
            "fra6",
            "erri-low",
            "erri-high",
            "china-hsr",
        ] {
            assert!(msg.contains(name), "{msg} lacks {name}");
        }
    }

    /// DOMAIN.md: k Av [-1/O - atan(O/Oc)/Oc] from 2pi/200 to 2pi/1 = 403 mm^2.
    #[test]
    fn fra4_profile_variance_is_403_mm2() {
        let (av, _, _) = FRA_TABLE[3];
        let prim = |o: f64| -1.0 / o - (o / FRA_OMEGA_C).atan() / FRA_OMEGA_C;
        let closed = FRA_K * av * (prim(omega(1.0)) - prim(omega(200.0))) * CM2_TO_MM2;
        assert!((closed - 403.0).abs() < 1.0, "closed form {closed}");
        let numeric = Spectrum::Fra4.variance(Param::VerticalProfile, 1.0, 200.0);
        assert!(
            (numeric - closed).abs() < 1e-6 * closed,
            "numeric {numeric} vs closed {closed}"
        );
        // Independent check of the quadrature: plain trapezoid in Omega.
        let (a, b) = (omega(200.0), omega(1.0));
        let n = 2_000_000;
        let h = (b - a) / n as f64;
        let f = |o: f64| Spectrum::Fra4.psd(Param::VerticalProfile, o);
        let trap: f64 = h * (0.5 * (f(a) + f(b)) + (1..n).map(|i| f(a + h * i as f64)).sum::<f64>());
        assert!((trap - closed).abs() < 1e-3 * closed, "trapezoid {trap}");
    }

    /// Closed forms of every FRA class and parameter by partial fractions.
    #[test]
    fn fra_variances_match_closed_forms() {
        let (wmin, wmax) = (1.0, 200.0);
        let (a, b) = (omega(wmax), omega(wmin));
        let oc = FRA_OMEGA_C;
        for (i, sp) in Spectrum::ALL[..6].iter().enumerate() {
            let (av, aa, os) = FRA_TABLE[i];
            let p1 = |o: f64| -1.0 / o - (o / oc).atan() / oc;
            // 1/((O^2+c^2)(O^2+s^2)) = [1/(O^2+s^2) - 1/(O^2+c^2)] / (c^2 - s^2)
            let p2 = |o: f64| ((o / os).atan() / os - (o / oc).atan() / oc) / (oc * oc - os * os);
            let want = [
                FRA_K * av * (p1(b) - p1(a)),
                FRA_K * aa * (p1(b) - p1(a)),
                4.0 * FRA_K * av * oc * oc * (p2(b) - p2(a)),
                4.0 * FRA_K * av * oc * oc * (p2(b) - p2(a)),
            ];
            for (param, w) in Param::ALL.into_iter().zip(want) {
                let w = w * CM2_TO_MM2;
                let got = sp.variance(param, wmin, wmax);
                assert!((got - w).abs() < 1e-6 * w, "{sp} {param:?}: {got} vs {w}");
            }
        }
    }

    /// Vertical and alignment ERRI by partial fractions, in m^2 then mm^2.
    #[test]
    fn erri_variances_match_closed_forms() {
        let (a, b) = (omega(200.0), omega(1.0));
        let (oc, or) = (ERRI_OC, ERRI_OR);
        let prim = |o: f64| oc * oc / (oc * oc - or * or) * ((o / or).atan() / or - (o / oc).atan() / oc);
        for (sp, t) in [(Spectrum::ErriLow, &ERRI_LOW), (Spectrum::ErriHigh, &ERRI_HIGH)] {
            for (param, amp) in [(Param::VerticalProfile, t.av), (Param::Alignment, t.aa)] {
                let w = amp * (prim(b) - prim(a)) * 1e6;
                let got = sp.variance(param, 1.0, 200.0);
                assert!((got - w).abs() < 1e-6 * w, "{sp} {param:?}: {got} vs {w}");
            }
        }
        // Cross level: 4 b^2 (Av / b^2) = 4 Av, so it must equal 4 x the gauge
        // form with Ag replaced by Av, whatever b is.
        let om = 0.3;
        let xl = Spectrum::ErriHigh.psd(Param::CrossLevel, om);
        let g = Spectrum::ErriHigh.psd(Param::Gauge, om);
        let expect = 4.0 * ERRI_HIGH.av / ERRI_HIGH.ag * g;
        assert!((xl - expect).abs() < 1e-12 * expect);
    }

    /// Piecewise power laws integrate in closed form in f; this checks the
    /// Omega conversion and the piece selection.
    #[test]
    fn china_variances_match_closed_forms_in_f() {
        let (f_lo, f_hi) = (1.0 / 200.0, 1.0 / 2.0);
        for param in Param::ALL {
            let t = china_table(param);
            let mut edges = vec![f_lo];
            edges.extend_from_slice(t.breaks);
            edges.push(f_hi);
            let want: f64 = (0..t.a.len())
                .map(|i| {
                    let e = 1.0 - t.n[i];
                    t.a[i] * (edges[i + 1].powf(e) - edges[i].powf(e)) / e
                })
                .sum();
            let got = Spectrum::ChinaHsr.variance(param, 2.0, 200.0);
            assert!((got - want).abs() < 1e-5 * want, "{param:?}: {got} vs {want}");
        }
    }

    /// The published pieces must meet at their breakpoints (a typo in A or n
    /// shows up as a jump).
    #[test]
    fn china_pieces_are_continuous() {
        for param in Param::ALL {
            let t = china_table(param);
            for (i, &b) in t.breaks.iter().enumerate() {
                let left = t.a[i] / b.powf(t.n[i]);
                let right = t.a[i + 1] / b.powf(t.n[i + 1]);
                assert!(
                    (left / right - 1.0).abs() < 0.005,
                    "{param:?} at {b}: {left} vs {right}"
                );
            }
        }
    }

    #[test]
    fn psd_is_zero_outside_positive_omega() {
        for sp in Spectrum::ALL {
            for p in Param::ALL {
                assert_eq!(sp.psd(p, 0.0), 0.0);
                assert_eq!(sp.psd(p, -1.0), 0.0);
                assert_eq!(sp.psd(p, f64::NAN), 0.0);
                assert!(sp.psd(p, 1.0) > 0.0);
            }
        }
    }
}

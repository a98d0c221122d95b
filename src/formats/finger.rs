//! Finger positions and impression types, as the records label an image (ANSI/NIST-ITL 1-2011
//! Table 8 "Friction ridge position codes" and Table 7 "Friction ridge impression types"; ISO/IEC
//! 19794-4:2011 uses the same codes for fingers 0–10).

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Which finger a scan holds. Written `right-index` etc. on the command line and in config,
/// and as its code (0–10) in the records.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FingerPosition {
    #[default]
    Unknown,
    RightThumb,
    RightIndex,
    RightMiddle,
    RightRing,
    RightLittle,
    LeftThumb,
    LeftIndex,
    LeftMiddle,
    LeftRing,
    LeftLittle,
}

impl FingerPosition {
    pub const ALL: [FingerPosition; 11] = [
        FingerPosition::Unknown,
        FingerPosition::RightThumb,
        FingerPosition::RightIndex,
        FingerPosition::RightMiddle,
        FingerPosition::RightRing,
        FingerPosition::RightLittle,
        FingerPosition::LeftThumb,
        FingerPosition::LeftIndex,
        FingerPosition::LeftMiddle,
        FingerPosition::LeftRing,
        FingerPosition::LeftLittle,
    ];

    /// The position code (FGP): 0 unknown, 1–5 right thumb … little, 6–10 left thumb … little.
    pub fn code(self) -> u8 {
        Self::ALL.iter().position(|&f| f == self).unwrap_or(0) as u8
    }

    pub fn from_code(code: u8) -> Option<FingerPosition> {
        Self::ALL.get(code as usize).copied()
    }

    pub fn name(self) -> &'static str {
        [
            "unknown",
            "right-thumb",
            "right-index",
            "right-middle",
            "right-ring",
            "right-little",
            "left-thumb",
            "left-index",
            "left-middle",
            "left-ring",
            "left-little",
        ][self.code() as usize]
    }
}

impl fmt::Display for FingerPosition {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for FingerPosition {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|f| f.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|f| f.name()).collect();
                format!("{s:?} is not a finger position ({})", names.join(", "))
            })
    }
}

/// The impression types a record may carry (ANSI/NIST-ITL 1-2011 Table 7; the same codes in
/// ISO/IEC 19794-4:2011): rollscan's prints are contactless rolled-equivalent, code 25
/// ("live-scan optical contactless rolled") by default; `output.impression` may name another.
pub const IMPRESSION_CODES: &[(u8, &str)] = &[
    (0, "live-scan plain"),
    (1, "live-scan rolled"),
    (2, "nonlive-scan plain"),
    (3, "nonlive-scan rolled"),
    (8, "live-scan vertical swipe"),
    (24, "live-scan optical contactless plain"),
    (25, "live-scan optical contactless rolled"),
    (26, "live-scan non-optical contactless plain"),
    (27, "live-scan non-optical contactless rolled"),
    (28, "other"),
    (29, "unknown"),
];

/// The default impression type: live-scan optical contactless rolled.
pub const CONTACTLESS_ROLLED: u8 = 25;

/// The description of an impression code rollscan may write, or `None`.
pub fn impression_name(code: u8) -> Option<&'static str> {
    IMPRESSION_CODES
        .iter()
        .find(|(c, _)| *c == code)
        .map(|(_, n)| *n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_codes_round_trip() {
        for f in FingerPosition::ALL {
            assert_eq!(f.name().parse::<FingerPosition>().unwrap(), f);
            assert_eq!(FingerPosition::from_code(f.code()), Some(f));
        }
        assert_eq!(FingerPosition::RightIndex.code(), 2);
        assert_eq!(FingerPosition::LeftLittle.code(), 10);
        assert!("right-pinky".parse::<FingerPosition>().is_err());
    }
}

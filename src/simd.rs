//! Runtime CPU-feature dispatch for the hot loops.
//!
//! The release build targets baseline x86-64 (SSE2), so it runs on any scanner host. The few
//! loops that dominate a scan (the decoder's per-level row sums, the SMACOF sweep) are also
//! compiled for AVX2 and picked at run time: the decoder's as the *same* Rust code compiled twice
//! ([`dispatch`]), the sweep as SSE2 and AVX2 intrinsics doing the same operations lane for lane.
//! Neither uses FMA (LLVM never contracts `a * b + c` into a fused multiply-add unless told to),
//! and every lane is an IEEE-754 operation that rounds the same at any width: the paths give
//! identical results bit for bit, which the tests check (each loop's unit test, and a replay of
//! a simulated scan at both levels in tests/cli/simd.rs).
//!
//! `ROLLSCAN_SIMD=baseline` in the environment forces the baseline path (to compare speed, or to
//! rule the wider path out); any other value, or none, uses what the CPU has.

use std::sync::OnceLock;

/// An instruction-set level a hot loop was compiled for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Level {
    /// Baseline x86-64 (SSE2), or any other architecture's default.
    Baseline,
    /// x86-64 with AVX2 (256-bit vectors), FMA left off.
    Avx2,
}

impl Level {
    pub fn name(self) -> &'static str {
        match self {
            Level::Baseline => "baseline",
            Level::Avx2 => "avx2",
        }
    }
}

/// The widest level this CPU runs, unless `ROLLSCAN_SIMD=baseline` asks for the baseline.
pub fn detected() -> Level {
    static LEVEL: OnceLock<Level> = OnceLock::new();
    *LEVEL.get_or_init(|| {
        if std::env::var("ROLLSCAN_SIMD").is_ok_and(|v| v == "baseline") {
            return Level::Baseline;
        }
        cpu_level()
    })
}

/// The widest level the CPU supports.
pub fn cpu_level() -> Level {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") {
            return Level::Avx2;
        }
    }
    Level::Baseline
}

/// Every level this CPU can run, baseline first (what the equality tests iterate over).
pub fn available() -> Vec<Level> {
    let mut v = vec![Level::Baseline];
    if cpu_level() == Level::Avx2 {
        v.push(Level::Avx2);
    }
    v
}

/// Defines `$name(level, args…)` that runs `$body`'s function compiled for `level`.
///
/// `$body` must be an `#[inline(always)]` function, so that each wrapper gets its own copy
/// compiled with the wrapper's target features. A level the CPU lacks is never asked for
/// ([`detected`] and [`available`] only return supported ones), and the wrapper falls back to
/// the baseline if it is.
macro_rules! dispatch {
    ($(#[$m:meta])* $vis:vis fn $name:ident $(<$($g:ident : $b:path),*>)? ($($a:ident : $t:ty),* $(,)?) $(-> $r:ty)? => $body:ident) => {
        $(#[$m])*
        $vis fn $name $(<$($g: $b),*>)? (level: $crate::simd::Level, $($a: $t),*) $(-> $r)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                fn wide $(<$($g: $b),*>)? ($($a: $t),*) $(-> $r)? {
                    $body($($a),*)
                }
                if level == $crate::simd::Level::Avx2 && std::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU has AVX2 (checked just above).
                    return unsafe { wide($($a),*) };
                }
            }
            let _ = level;
            $body($($a),*)
        }
    };
}
pub(crate) use dispatch;

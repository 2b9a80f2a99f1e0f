//! Which CPU kernels libtorch runs, and so whether a training gives the same bits on
//! every x86-64 CPU.
//!
//! libtorch picks kernels by instruction set at run time: MKL's GEMMs by CPU branch
//! (SSE4.2, AVX2, AVX-512, AMX), ATen's vectorised element-wise and reduction kernels
//! by `ATEN_CPU_CAPABILITY` (default, avx2, avx512), oneDNN by its own dispatch. Each
//! branch sums in its own order, so the same BC training produced different policies
//! on an AVX2 and an AVX-512 machine, and then different science.
//!
//! Three modes, chosen by `FLYWHEEL_KERNELS` (measured on this project's 2-core Xeon
//! with AVX-512 and AMX, BC on 100 peg-slot demos, 10 epochs, one thread; README):
//!
//! | mode | MKL | ATen | oneDNN | same bits on | training time |
//! | --- | --- | --- | --- | --- | --- |
//! | `avx2` (default) | `MKL_CBWR=AVX2,STRICT` | `avx2` | `AVX2` | every Intel CPU with AVX2 (Haswell, 2013, and later) | 1.12x native |
//! | `compatible` | `MKL_CBWR=COMPATIBLE,STRICT` | `default` | `SSE41` | every x86-64 CPU | 2.8x native |
//! | `native` | the environment's (`AUTO,STRICT` if unset) | the environment's | the environment's | one CPU model | 1x |
//!
//! `STRICT` also removes the dependence on operand alignment that made trainings
//! differ under load. Variables that would steer MKL elsewhere
//! (`MKL_ENABLE_INSTRUCTIONS`, `MKL_DEBUG_CPU_TYPE`) are removed in the pinned modes.
//! The mode is recorded in every policy flywheel trains.
//!
//! What the modes cannot pin. MKL runs its AVX2 branch on Intel CPUs only: on AMD CPUs,
//! and Intel ones without AVX2, `avx2` mode falls back to MKL's own dispatch (its
//! documentation says so), and flywheel warns that bits may differ there; `compatible`
//! is the mode for mixed fleets. glibc's libm picks FMA or non-FMA variants of `exp`
//! and `log` by CPU (ifuncs): both are within half an ulp and almost always agree, but
//! not provably always.

use serde::Serialize;

/// The variable that chooses the mode: `portable` (default) or `native`.
pub const ENV: &str = "FLYWHEEL_KERNELS";

/// The variables the pinned modes set.
pub const PINNED_KEYS: [&str; 3] = ["MKL_CBWR", "ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA"];

/// What the pinned modes remove.
pub const STEERING: [&str; 2] = ["MKL_ENABLE_INSTRUCTIONS", "MKL_DEBUG_CPU_TYPE"];

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Kernels {
    Avx2,
    Compatible,
    Native,
}

impl Kernels {
    /// The mode `FLYWHEEL_KERNELS` asks for; an unknown value is an error naming it.
    pub fn from_env() -> Result<Kernels, String> {
        match std::env::var(ENV).as_deref() {
            Err(_) | Ok("" | "avx2") => Ok(Kernels::Avx2),
            Ok("compatible") => Ok(Kernels::Compatible),
            Ok("native") => Ok(Kernels::Native),
            Ok(other) => Err(format!("{ENV}={other}: expected avx2 (the default), compatible or native")),
        }
    }

    /// The values of [`PINNED_KEYS`] this mode sets; `None` for native.
    pub fn pinned(self) -> Option<[&'static str; 3]> {
        match self {
            Kernels::Avx2 => Some(["AVX2,STRICT", "avx2", "AVX2"]),
            Kernels::Compatible => Some(["COMPATIBLE,STRICT", "default", "SSE41"]),
            Kernels::Native => None,
        }
    }

    /// Sets this process's environment for the mode `FLYWHEEL_KERNELS` asks for, and
    /// returns it. Native mode still asks MKL for alignment-independent results
    /// (`MKL_CBWR=AUTO,STRICT`) unless the environment chose a mode.
    ///
    /// # Safety
    /// Changes the environment: call it before any other thread exists and before
    /// libtorch runs its first operation (libtorch and MKL read these once).
    pub unsafe fn configure() -> Result<Kernels, String> {
        let mode = Kernels::from_env()?;
        // SAFETY: the caller guarantees that no other thread exists.
        unsafe {
            match mode.pinned() {
                Some(values) => {
                    for (key, value) in PINNED_KEYS.into_iter().zip(values) {
                        std::env::set_var(key, value);
                    }
                    for key in STEERING {
                        std::env::remove_var(key);
                    }
                }
                None => {
                    if std::env::var_os("MKL_CBWR").is_none() {
                        std::env::set_var("MKL_CBWR", "AUTO,STRICT");
                    }
                }
            }
        }
        Ok(mode)
    }

    /// Why this CPU may not give the mode's bits, if it may not: MKL runs its AVX2
    /// branch on Intel CPUs with AVX2 and FMA only.
    pub fn caveat(self) -> Option<String> {
        if self != Kernels::Avx2 {
            return None;
        }
        let (vendor, avx2) = cpu();
        (vendor != "GenuineIntel" || !avx2).then(|| {
            format!(
                "this CPU ({vendor}{}) cannot run MKL's AVX2 branch, so policies trained here may differ in bits from those of Intel AVX2 machines; {ENV}=compatible gives the same bits on every x86-64 CPU (about 2.8x the training time)",
                if avx2 { "" } else { ", no AVX2" }
            )
        })
    }

    /// What a policy records of the kernels it was trained with: the mode and the
    /// settings in force. In the pinned modes these are [`Kernels::pinned`]'s, whatever
    /// the CPU, so the record (and the policy's id) does not depend on the machine.
    pub fn record() -> serde_json::Value {
        let mode = Kernels::from_env().unwrap_or(Kernels::Avx2);
        let mut settings = serde_json::Map::new();
        let keys = PINNED_KEYS.into_iter().chain(STEERING);
        for key in keys {
            if let Ok(value) = std::env::var(key) {
                settings.insert(key.to_owned(), value.into());
            }
        }
        serde_json::json!({ "mode": mode, "settings": settings })
    }
}

/// The CPU's vendor string and whether it has AVX2 and FMA.
fn cpu() -> (String, bool) {
    #[cfg(target_arch = "x86_64")]
    {
        // CPUID leaf 0 (the vendor string) exists on every x86-64 CPU.
        let leaf = std::arch::x86_64::__cpuid(0);
        let bytes: Vec<u8> = [leaf.ebx, leaf.edx, leaf.ecx].iter().flat_map(|r| r.to_le_bytes()).collect();
        let avx2 = std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma");
        (String::from_utf8_lossy(&bytes).into_owned(), avx2)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        (std::env::consts::ARCH.to_owned(), false)
    }
}

/// Sets the intra-op threads libtorch uses in this process (for inference and
/// training alike); slots and rollout threads set 1, as batch-1 inference gains nothing
/// from more.
pub fn set_torch_threads(n: usize) {
    tch::set_num_threads(i32::try_from(n.max(1)).unwrap_or(i32::MAX));
}

/// libtorch's intra-op threads in this process.
pub fn torch_threads() -> usize {
    usize::try_from(tch::get_num_threads()).unwrap_or(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pinned_modes_name_a_value_for_every_key() {
        assert_eq!(Kernels::Avx2.pinned(), Some(["AVX2,STRICT", "avx2", "AVX2"]));
        assert_eq!(Kernels::Compatible.pinned().unwrap()[0], "COMPATIBLE,STRICT");
        assert_eq!(Kernels::Native.pinned(), None);
        assert_eq!(Kernels::Native.caveat(), None);
    }
}

//! `--device cpu|cuda[:N]`: the device a command runs its model on; `--dtype
//! f32|bf16|f16`: the floating-point type it runs in.

use std::fmt;
use std::str::FromStr;

use candle_core::{DType, Device};
use clap::Args;

/// A device as the command line names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceChoice {
    Cpu,
    /// The CUDA GPU of this ordinal (`cuda` is `cuda:0`).
    Cuda(usize),
}

impl FromStr for DeviceChoice {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda(0)),
            _ => match s.strip_prefix("cuda:") {
                Some(n) => n.parse().map(Self::Cuda).map_err(|_| {
                    format!(
                        "{s:?}: the GPU ordinal {n:?} is not a whole number (cuda:0, cuda:1, ...)"
                    )
                }),
                None => Err(format!("{s:?}: expected cpu, cuda or cuda:N")),
            },
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        match self {
            Self::Cpu => write!(f, "cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceChoice {
    /// The device, opened. A CUDA device fails with an error naming the `cuda` feature in
    /// a build without it, and naming the device where it cannot be opened (no such GPU,
    /// no driver).
    pub fn open(self) -> anyhow::Result<Device> {
        match self {
            Self::Cpu => Ok(Device::Cpu),
            Self::Cuda(_) if !candle_core::utils::cuda_is_available() => anyhow::bail!(
                "--device {self}: this avavla was built without its `cuda` feature; build it \
                 with `cargo build --release -p avavla --features cuda` (docs/installation.md)"
            ),
            Self::Cuda(n) => Device::new_cuda(n).map_err(|e| {
                anyhow::anyhow!("--device {self}: CUDA device {n} could not be opened: {e}")
            }),
        }
    }
}

#[derive(Args, Debug, Clone)]
pub struct DeviceArg {
    /// Device the model runs on: cpu, cuda (the first GPU) or cuda:N (GPU N; a build with
    /// the `cuda` feature).
    #[arg(long, default_value = "cpu")]
    device: DeviceChoice,
}

impl DeviceArg {
    pub fn open(&self) -> anyhow::Result<Device> {
        self.device.open()
    }
}

/// The floating-point type of a model's weights and activations.
#[derive(Args, Debug, Clone)]
pub struct DtypeArg {
    /// Floating-point type of the model's weights and activations: f32, bf16 or f16.
    /// Checkpoint tensors stored in another type are converted on load (an OpenVLA-OFT
    /// release's bf16 shards stay bf16 in bf16). On the CPU a bf16 product runs as an f32
    /// product of the bf16 values, rounded to bf16: there to check what a GPU computes, not
    /// for speed.
    #[arg(long, default_value = "f32", value_parser = parse_dtype)]
    dtype: DType,
}

impl DtypeArg {
    pub fn get(&self) -> DType {
        self.dtype
    }
}

fn parse_dtype(s: &str) -> Result<DType, String> {
    match s {
        "f32" => Ok(DType::F32),
        "bf16" => Ok(DType::BF16),
        "f16" => Ok(DType::F16),
        _ => Err(format!("{s:?}: expected f32, bf16 or f16")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_parse_and_print_back() {
        for (arg, device, shown) in [
            ("cpu", DeviceChoice::Cpu, "cpu"),
            ("cuda", DeviceChoice::Cuda(0), "cuda:0"),
            ("cuda:0", DeviceChoice::Cuda(0), "cuda:0"),
            ("cuda:3", DeviceChoice::Cuda(3), "cuda:3"),
        ] {
            assert_eq!(arg.parse::<DeviceChoice>(), Ok(device), "{arg}");
            assert_eq!(device.to_string(), shown);
        }
    }

    #[test]
    fn bad_devices_are_named() {
        for (arg, says) in [
            ("gpu", "\"gpu\": expected cpu, cuda or cuda:N"),
            ("CPU", "\"CPU\": expected cpu, cuda or cuda:N"),
            ("cuda:", "the GPU ordinal \"\" is not a whole number"),
            ("cuda:one", "the GPU ordinal \"one\" is not a whole number"),
            ("cuda:-1", "the GPU ordinal \"-1\" is not a whole number"),
        ] {
            let err = arg.parse::<DeviceChoice>().unwrap_err();
            assert!(err.contains(says), "{arg}: {err}");
        }
    }

    #[test]
    fn dtypes_parse_and_others_are_named() {
        for (arg, dtype) in [
            ("f32", DType::F32),
            ("bf16", DType::BF16),
            ("f16", DType::F16),
        ] {
            assert_eq!(parse_dtype(arg), Ok(dtype));
            assert!(avavla_model::policy::DTYPES.contains(&dtype), "{arg}");
        }
        for arg in ["F32", "float32", "f64", "u8", ""] {
            let err = parse_dtype(arg).unwrap_err();
            assert_eq!(err, format!("{arg:?}: expected f32, bf16 or f16"));
        }
    }

    #[test]
    fn the_cpu_opens() {
        assert!(DeviceChoice::Cpu.open().unwrap().is_cpu());
    }

    #[test]
    #[cfg(not(feature = "cuda"))]
    fn cuda_without_the_feature_names_the_feature() {
        let err = DeviceChoice::Cuda(1).open().unwrap_err().to_string();
        assert!(err.starts_with("--device cuda:1: "), "{err}");
        assert!(err.contains("without its `cuda` feature"), "{err}");
        assert!(err.contains("--features cuda"), "{err}");
    }

    #[test]
    #[cfg(feature = "cuda")]
    fn an_absent_gpu_is_named() {
        // No machine has a GPU of this ordinal.
        let err = DeviceChoice::Cuda(999).open().unwrap_err().to_string();
        assert!(
            err.starts_with("--device cuda:999: CUDA device 999 could not be opened"),
            "{err}"
        );
    }
}

//! [`Host`]: the CPU a measurement ran on, written into the reports beside their numbers.
//!
//! On the CPU, candle's matmul is gemm's, which picks its microkernels by SIMD level
//! (AVX-512 where present) and its blocking from the cache sizes and associativity, so the
//! order of every sum depends on the host: training is deterministic per binary and host
//! kind, not across hosts, and two reports are comparable bit for bit only when their
//! hosts match. Nothing here is in a crate of the field: `std` detects the SIMD features,
//! the rest is read from Linux's `/proc` and `/sys` (absent elsewhere: left empty).

use std::path::Path;

use serde::Serialize;

/// One cache of the first CPU, as Linux describes it in
/// `/sys/devices/system/cpu/cpu0/cache/index*/`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Cache {
    pub level: u32,
    /// `Data`, `Instruction` or `Unified`.
    pub kind: String,
    pub size_kib: u64,
    /// Ways of associativity (0 where Linux does not say).
    pub ways: u32,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Host {
    /// `/proc/cpuinfo`'s first `model name` (empty where there is none).
    pub cpu: String,
    pub logical_cpus: usize,
    /// The SIMD features gemm dispatches on that this CPU has, widest first.
    pub simd: Vec<String>,
    pub caches: Vec<Cache>,
}

impl Host {
    /// The machine this process runs on.
    pub fn this() -> Host {
        Host::read(
            Path::new("/proc/cpuinfo"),
            Path::new("/sys/devices/system/cpu/cpu0/cache"),
        )
    }

    /// The host described by a `cpuinfo` file and a `cache` directory in Linux's layout;
    /// what is missing or unreadable stays empty.
    pub fn read(cpuinfo: &Path, cache_dir: &Path) -> Host {
        let cpu = std::fs::read_to_string(cpuinfo)
            .ok()
            .and_then(|text| {
                text.lines()
                    .filter_map(|l| l.split_once(':'))
                    .find(|(k, _)| k.trim() == "model name")
                    .map(|(_, v)| v.trim().to_string())
            })
            .unwrap_or_default();
        Host {
            cpu,
            logical_cpus: std::thread::available_parallelism().map_or(0, |n| n.get()),
            simd: simd_features(),
            caches: read_caches(cache_dir),
        }
    }

    /// One line for a report: `AMD EPYC 7B13, avx2+fma, L1d 32 KiB 8-way, L2 512 KiB ...`.
    pub fn summary(&self) -> String {
        let mut parts = vec![if self.cpu.is_empty() {
            "unknown CPU".to_string()
        } else {
            self.cpu.clone()
        }];
        parts.push(format!("{} logical CPUs", self.logical_cpus));
        parts.push(if self.simd.is_empty() {
            "no SIMD detected".to_string()
        } else {
            self.simd.join("+")
        });
        for c in self.caches.iter().filter(|c| c.kind != "Instruction") {
            let name = match c.kind.as_str() {
                "Data" => format!("L{}d", c.level),
                _ => format!("L{}", c.level),
            };
            let ways = if c.ways > 0 {
                format!(" {}-way", c.ways)
            } else {
                String::new()
            };
            parts.push(format!("{name} {} KiB{ways}", c.size_kib));
        }
        parts.join(", ")
    }
}

#[cfg(target_arch = "x86_64")]
fn simd_features() -> Vec<String> {
    let mut out = Vec::new();
    if std::arch::is_x86_feature_detected!("avx512f") {
        out.push("avx512f");
    }
    if std::arch::is_x86_feature_detected!("avx2") {
        out.push("avx2");
    }
    if std::arch::is_x86_feature_detected!("fma") {
        out.push("fma");
    }
    out.into_iter().map(String::from).collect()
}

#[cfg(target_arch = "aarch64")]
fn simd_features() -> Vec<String> {
    let mut out = Vec::new();
    if std::arch::is_aarch64_feature_detected!("neon") {
        out.push("neon".to_string());
    }
    out
}

#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
fn simd_features() -> Vec<String> {
    Vec::new()
}

/// `index0`, `index1`, ... of a Linux cache directory, in index order.
fn read_caches(dir: &Path) -> Vec<Cache> {
    let read = |index: &Path, name: &str| -> Option<String> {
        std::fs::read_to_string(index.join(name))
            .ok()
            .map(|s| s.trim().to_string())
    };
    let mut caches = Vec::new();
    for i in 0.. {
        let index = dir.join(format!("index{i}"));
        if !index.is_dir() {
            break;
        }
        let (Some(level), Some(kind), Some(size)) = (
            read(&index, "level").and_then(|s| s.parse().ok()),
            read(&index, "type"),
            read(&index, "size").and_then(|s| parse_kib(&s)),
        ) else {
            continue;
        };
        let ways = read(&index, "ways_of_associativity")
            .and_then(|s| s.parse().ok())
            .unwrap_or(0);
        caches.push(Cache {
            level,
            kind,
            size_kib: size,
            ways,
        });
    }
    caches
}

/// Linux's cache sizes: `32K`, `8192K`, `8M`, or bytes without a suffix.
fn parse_kib(s: &str) -> Option<u64> {
    let (digits, unit) = s.split_at(s.find(|c: char| !c.is_ascii_digit()).unwrap_or(s.len()));
    let n: u64 = digits.parse().ok()?;
    match unit {
        "K" => Some(n),
        "M" => Some(n * 1024),
        "G" => Some(n * 1024 * 1024),
        "" => Some(n / 1024),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_index(dir: &Path, i: usize, level: &str, kind: &str, size: &str, ways: &str) {
        let index = dir.join(format!("index{i}"));
        std::fs::create_dir_all(&index).unwrap();
        for (name, value) in [
            ("level", level),
            ("type", kind),
            ("size", size),
            ("ways_of_associativity", ways),
        ] {
            std::fs::write(index.join(name), format!("{value}\n")).unwrap();
        }
    }

    #[test]
    fn reads_the_cpu_and_caches_in_linux_layout() {
        let tmp = tempfile::tempdir().unwrap();
        let cpuinfo = tmp.path().join("cpuinfo");
        std::fs::write(
            &cpuinfo,
            "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13\n\
             flags\t\t: fpu avx2\n\nprocessor\t: 1\nmodel name\t: AMD EPYC 7B13\n",
        )
        .unwrap();
        let cache = tmp.path().join("cache");
        write_index(&cache, 0, "1", "Data", "32K", "8");
        write_index(&cache, 1, "1", "Instruction", "32K", "8");
        write_index(&cache, 2, "2", "Unified", "512K", "8");
        write_index(&cache, 3, "3", "Unified", "32M", "16");
        let host = Host::read(&cpuinfo, &cache);
        assert_eq!(host.cpu, "AMD EPYC 7B13");
        assert_eq!(
            host.caches,
            vec![
                Cache {
                    level: 1,
                    kind: "Data".into(),
                    size_kib: 32,
                    ways: 8
                },
                Cache {
                    level: 1,
                    kind: "Instruction".into(),
                    size_kib: 32,
                    ways: 8
                },
                Cache {
                    level: 2,
                    kind: "Unified".into(),
                    size_kib: 512,
                    ways: 8
                },
                Cache {
                    level: 3,
                    kind: "Unified".into(),
                    size_kib: 32 * 1024,
                    ways: 16
                },
            ]
        );
        let line = host.summary();
        assert!(line.starts_with("AMD EPYC 7B13, "), "{line}");
        assert!(
            line.ends_with("L1d 32 KiB 8-way, L2 512 KiB 8-way, L3 32768 KiB 16-way"),
            "{line}"
        );
    }

    #[test]
    fn missing_files_leave_the_fields_empty() {
        let tmp = tempfile::tempdir().unwrap();
        let host = Host::read(&tmp.path().join("none"), &tmp.path().join("none"));
        assert_eq!(host.cpu, "");
        assert!(host.caches.is_empty());
        assert!(host.summary().starts_with("unknown CPU, "));
    }

    #[test]
    fn cache_sizes_in_linux_units() {
        assert_eq!(parse_kib("48K"), Some(48));
        assert_eq!(parse_kib("8M"), Some(8192));
        assert_eq!(parse_kib("65536"), Some(64));
        assert_eq!(parse_kib("12Q"), None);
        assert_eq!(parse_kib(""), None);
    }
}

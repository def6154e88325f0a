//! How many compute threads to run by default: one per physical core this process may use.
//!
//! The kernels are bound by FMA throughput, which the two SMT siblings of a core share, so a
//! second thread per core adds scheduling and cache pressure and no arithmetic. Linux says which
//! logical CPUs share a core in sysfs (`cpuN/topology/core_id` and `physical_package_id`); the
//! CPUs this process may run on are in `/proc/self/status` (`Cpus_allowed_list`, the affinity
//! mask `taskset` and container runtimes set). [`std::thread::available_parallelism`] already
//! counts the affinity mask and a cgroup CPU quota, so it caps the result; it is also the
//! fallback where sysfs tells nothing (other systems, a sandbox without `/sys`).

use std::collections::BTreeSet;
use std::path::Path;

/// Where Linux describes the logical CPUs.
const SYSFS_CPUS: &str = "/sys/devices/system/cpu";
/// The environment variable rayon reads for its pool size; an explicit value wins.
const RAYON_NUM_THREADS: &str = "RAYON_NUM_THREADS";

/// The default size of the compute pool: `RAYON_NUM_THREADS` where it is set to a positive
/// number, else the physical cores this process may run on ([`physical_cores`]).
pub fn default_num_threads() -> usize {
    std::env::var(RAYON_NUM_THREADS)
        .ok()
        .and_then(|v| v.trim().parse::<usize>().ok())
        .filter(|&n| n > 0)
        .unwrap_or_else(physical_cores)
}

/// The physical cores (SMT siblings counted once) among the CPUs this process may run on,
/// capped by [`std::thread::available_parallelism`] (which counts a cgroup CPU quota); that
/// count alone where the topology cannot be read. At least 1.
pub fn physical_cores() -> usize {
    let logical = std::thread::available_parallelism().map_or(1, |n| n.get());
    let allowed = std::fs::read_to_string("/proc/self/status").ok().and_then(|s| allowed_cpus(&s));
    match physical_cores_in(Path::new(SYSFS_CPUS), allowed.as_ref()) {
        Some(physical) => physical.min(logical),
        None => logical,
    }
}

/// The distinct `(physical_package_id, core_id)` of the `cpuN` folders under `sysfs` whose N is
/// in `allowed` (every one where `allowed` is `None`); `None` where no CPU's topology is there.
pub fn physical_cores_in(sysfs: &Path, allowed: Option<&BTreeSet<usize>>) -> Option<usize> {
    let mut cores = BTreeSet::new();
    for entry in std::fs::read_dir(sysfs).ok()?.flatten() {
        let name = entry.file_name();
        let Some(cpu) = name.to_str().and_then(|n| n.strip_prefix("cpu")).and_then(|n| n.parse::<usize>().ok()) else {
            continue; // cpufreq, cpuidle, online, ...
        };
        if allowed.is_some_and(|set| !set.contains(&cpu)) {
            continue;
        }
        let topology = entry.path().join("topology");
        let read = |file: &str| std::fs::read_to_string(topology.join(file)).ok()?.trim().parse::<i64>().ok();
        // An offline CPU has no topology folder: it runs nothing.
        if let (Some(package), Some(core)) = (read("physical_package_id"), read("core_id")) {
            cores.insert((package, core));
        }
    }
    (!cores.is_empty()).then_some(cores.len())
}

/// The CPUs of the `Cpus_allowed_list:` line of a `/proc/PID/status` text.
pub fn allowed_cpus(status: &str) -> Option<BTreeSet<usize>> {
    let list = status.lines().find_map(|l| l.strip_prefix("Cpus_allowed_list:"))?;
    parse_cpu_list(list.trim())
}

/// A kernel CPU list: `0-3,8,10-11`. `None` where it does not parse.
pub fn parse_cpu_list(list: &str) -> Option<BTreeSet<usize>> {
    let mut cpus = BTreeSet::new();
    for part in list.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        match part.split_once('-') {
            Some((first, last)) => {
                let (first, last) = (first.parse::<usize>().ok()?, last.parse::<usize>().ok()?);
                if first > last {
                    return None;
                }
                cpus.extend(first..=last);
            }
            None => {
                cpus.insert(part.parse().ok()?);
            }
        }
    }
    Some(cpus)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    /// A fake `/sys/devices/system/cpu`: `(cpu, package, core)` per logical CPU; `None` topology
    /// for an offline one.
    fn fake_sysfs(tag: &str, cpus: &[(usize, Option<(i64, i64)>)]) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("cstr-cpus-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        for &(cpu, topology) in cpus {
            let cpu_dir = dir.join(format!("cpu{cpu}"));
            std::fs::create_dir_all(&cpu_dir).unwrap();
            if let Some((package, core)) = topology {
                std::fs::create_dir_all(cpu_dir.join("topology")).unwrap();
                std::fs::write(cpu_dir.join("topology/physical_package_id"), format!("{package}\n")).unwrap();
                std::fs::write(cpu_dir.join("topology/core_id"), format!("{core}\n")).unwrap();
            }
        }
        // What sysfs also holds beside the cpuN folders.
        std::fs::create_dir_all(dir.join("cpufreq")).unwrap();
        std::fs::write(dir.join("online"), "0-7\n").unwrap();
        dir
    }

    #[test]
    fn smt_siblings_count_once_per_core_and_package() {
        // Two packages of two cores, two threads each (Linux numbers the siblings last).
        let topology = [(0, 0), (0, 1), (1, 0), (1, 1), (0, 0), (0, 1), (1, 0), (1, 1)];
        let cpus: Vec<_> = topology.iter().enumerate().map(|(cpu, &t)| (cpu, Some(t))).collect();
        let dir = fake_sysfs("smt", &cpus);
        assert_eq!(physical_cores_in(&dir, None), Some(4));
        // Pinned to CPUs 0 and 4, the two threads of one core: one core.
        assert_eq!(physical_cores_in(&dir, Some(&parse_cpu_list("0,4").unwrap())), Some(1));
        assert_eq!(physical_cores_in(&dir, Some(&parse_cpu_list("0-2").unwrap())), Some(3));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn offline_cpus_and_missing_topology_are_not_counted() {
        let dir = fake_sysfs("offline", &[(0, Some((0, 0))), (1, Some((0, 1))), (2, None)]);
        assert_eq!(physical_cores_in(&dir, None), Some(2));
        let empty = fake_sysfs("empty", &[(0, None)]);
        assert_eq!(physical_cores_in(&empty, None), None, "no topology: the caller falls back");
        assert_eq!(physical_cores_in(&dir.join("absent"), None), None);
        std::fs::remove_dir_all(&dir).unwrap();
        std::fs::remove_dir_all(&empty).unwrap();
    }

    #[test]
    fn cpu_lists_parse_as_the_kernel_writes_them() {
        assert_eq!(parse_cpu_list("0-3,8,10-11").unwrap().into_iter().collect::<Vec<_>>(), [0, 1, 2, 3, 8, 10, 11]);
        assert_eq!(parse_cpu_list("5").unwrap().len(), 1);
        assert!(parse_cpu_list("3-1").is_none());
        assert!(parse_cpu_list("a-b").is_none());
        let status = "Name:\tcstr-cli\nCpus_allowed:\tff\nCpus_allowed_list:\t0-1,6\nMems_allowed:\t1\n";
        assert_eq!(allowed_cpus(status).unwrap().into_iter().collect::<Vec<_>>(), [0, 1, 6]);
        assert!(allowed_cpus("Name:\tx\n").is_none());
    }

    #[test]
    fn this_machine_has_at_least_one_core_and_no_more_than_its_cpus() {
        let logical = std::thread::available_parallelism().unwrap().get();
        assert!((1..=logical).contains(&physical_cores()), "{} of {logical}", physical_cores());
    }
}

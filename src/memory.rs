//! The memory this process may use, as the kernel will enforce it: the machine's memory, or less where a cgroup
//! (a container's limit, a Kubernetes pod's `resources.limits.memory`) caps it. The server sizes its budgets to it
//! so that a flood of requests is answered 429 instead of ending in an OOM kill.
//!
//! No crate reads the limit of the process's own cgroup under cgroup v1 without a cgroup namespace (sysinfo reads
//! the mount's root only), so this reads `/proc/self/cgroup` and the controller's files itself.

use std::path::{Path, PathBuf};

/// Where the cgroup controllers are mounted (v1: one directory per controller; v2: one tree).
const CGROUP_ROOT: &str = "/sys/fs/cgroup";

/// The smallest memory limit over the machine and the cgroups this process belongs to, in bytes; `None` off Linux.
pub fn limit() -> Option<u64> {
    let machine = machine_memory();
    let cgroup =
        std::fs::read_to_string("/proc/self/cgroup").ok().and_then(|c| cgroup_limit(Path::new(CGROUP_ROOT), &c));
    match (machine, cgroup) {
        (Some(m), Some(c)) => Some(m.min(c)),
        (m, c) => m.or(c),
    }
}

/// This process's resident memory now (`VmRSS`), in bytes.
pub fn resident() -> Option<u64> {
    kib_field("/proc/self/status", "VmRSS:")
}

/// This process's peak resident memory so far (`VmHWM`), in bytes.
pub fn peak_resident() -> Option<u64> {
    kib_field("/proc/self/status", "VmHWM:")
}

/// The machine's memory (`MemTotal`), in bytes.
fn machine_memory() -> Option<u64> {
    kib_field("/proc/meminfo", "MemTotal:")
}

/// The value of a `Name:   123 kB` line of a /proc file, in bytes.
fn kib_field(file: &str, name: &str) -> Option<u64> {
    let text = std::fs::read_to_string(file).ok()?;
    let kib: u64 = text.lines().find(|l| l.starts_with(name))?.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// The smallest memory limit of the cgroups named in `proc_self_cgroup` (the text of /proc/self/cgroup), read under
/// `root`: the v1 memory controller's `memory.limit_in_bytes` and the v2 tree's `memory.max`, in the process's own
/// group and every group above it (a parent's limit holds for its children). A group missing under the mount — a
/// container that mounts only its own group, at the root, without a cgroup namespace — is skipped.
fn cgroup_limit(root: &Path, proc_self_cgroup: &str) -> Option<u64> {
    let mut limits = Vec::new();
    for line in proc_self_cgroup.lines() {
        let mut fields = line.splitn(3, ':');
        let (Some(_), Some(controllers), Some(path)) = (fields.next(), fields.next(), fields.next()) else {
            continue;
        };
        let (mount, file) = if controllers.split(',').any(|c| c == "memory") {
            (root.join("memory"), "memory.limit_in_bytes")
        } else if controllers.is_empty() {
            (root.to_path_buf(), "memory.max")
        } else {
            continue;
        };
        for group in groups(&mount, path) {
            if let Some(limit) = read_limit(&group.join(file)) {
                limits.push(limit);
            }
        }
    }
    limits.into_iter().min()
}

/// `mount` joined with `path` and with each of its ancestors, up to `mount` itself.
fn groups(mount: &Path, path: &str) -> Vec<PathBuf> {
    let mut out = vec![mount.to_path_buf()];
    let mut group = mount.to_path_buf();
    for part in path.split('/').filter(|p| !p.is_empty() && *p != "." && *p != "..") {
        group.push(part);
        out.push(group.clone());
    }
    out
}

/// A limit file's value: `max` (v2) and v1's "unlimited" (a page-rounded `i64::MAX`) are no limit.
fn read_limit(file: &Path) -> Option<u64> {
    let text = std::fs::read_to_string(file).ok()?;
    let value: u64 = text.trim().parse().ok()?;
    (value < (1 << 62)).then_some(value)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(path: &Path, text: &str) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, text).unwrap();
    }

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("geoattn-memory-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn a_v1_group_and_its_parents_cap_the_memory() {
        let root = scratch("v1");
        write(&root.join("memory/memory.limit_in_bytes"), "9223372036854771712\n");
        write(&root.join("memory/jobs/memory.limit_in_bytes"), "2147483648\n");
        write(&root.join("memory/jobs/soak/memory.limit_in_bytes"), "805306368\n");
        let own = "4:memory:/jobs/soak\n3:cpu,cpuacct:/\n0::/\n";
        assert_eq!(cgroup_limit(&root, own), Some(805_306_368));
        assert_eq!(cgroup_limit(&root, "4:memory:/jobs\n"), Some(2_147_483_648));
        assert_eq!(cgroup_limit(&root, "4:memory:/\n"), None, "unlimited");
        // A container that mounts its own group at the root names a path the mount does not have.
        write(&root.join("memory/memory.limit_in_bytes"), "536870912\n");
        assert_eq!(cgroup_limit(&root, "4:memory:/docker/abc\n"), Some(536_870_912));
    }

    #[test]
    fn a_v2_tree_caps_the_memory_with_memory_max() {
        let root = scratch("v2");
        write(&root.join("memory.max"), "max\n");
        write(&root.join("kubepods/pod1/memory.max"), "1073741824\n");
        assert_eq!(cgroup_limit(&root, "0::/kubepods/pod1\n"), Some(1_073_741_824));
        assert_eq!(cgroup_limit(&root, "0::/\n"), None);
        assert_eq!(cgroup_limit(&root, "garbage\n0::/../..\n"), None, "no path out of the mount");
    }

    #[test]
    fn this_machine_has_a_limit_and_a_resident_size() {
        let limit = limit().expect("Linux");
        let resident = resident().expect("Linux");
        assert!(resident > 0 && resident < limit, "{resident} of {limit}");
    }
}

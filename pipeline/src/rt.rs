//! Real-time thread set-up: monotonic clock, core pinning, SCHED_FIFO, mlockall, a malloc
//! that keeps its memory, and the per-thread counters the stage reports read.
//!
//! Each call reports failure as a message; the caller decides (via `require_rt`) whether that
//! is a warning or a start-up error. On this project's shared CI VM none of the privileges are
//! granted, so the warnings are the normal case there.

/// CLOCK_MONOTONIC in nanoseconds: the time base of every timestamp in the frame contract.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own; CLOCK_MONOTONIC always exists.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleep until an absolute CLOCK_MONOTONIC time (no drift accumulates over periods).
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: plain syscall on a timespec we own; EINTR just returns early, which callers
    // tolerate (they re-check their stop flag and the clock).
    unsafe {
        libc::clock_nanosleep(
            libc::CLOCK_MONOTONIC,
            libc::TIMER_ABSTIME,
            &ts,
            core::ptr::null_mut(),
        )
    };
}

/// Busy-wait for `us` microseconds (fault injection: an artificially slow stage).
pub fn spin_for_us(us: u64) {
    if us == 0 {
        return;
    }
    let end = now_ns() + us * 1000;
    while now_ns() < end {
        core::hint::spin_loop();
    }
}

/// Pin the calling thread to one CPU core.
pub fn pin_current_thread(core: usize) -> Result<(), String> {
    // SAFETY: cpu_set_t is plain data; CPU_SET stays within its fixed size for core < 1024.
    unsafe {
        if core >= libc::CPU_SETSIZE as usize {
            return Err(format!("core {core} beyond CPU_SETSIZE"));
        }
        let mut set: libc::cpu_set_t = core::mem::zeroed();
        libc::CPU_SET(core, &mut set);
        if libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(format!(
                "pinning to core {core} failed: {}",
                std::io::Error::last_os_error()
            ));
        }
    }
    Ok(())
}

/// Give the calling thread SCHED_FIFO at `priority` (1..=99). Needs CAP_SYS_NICE or an
/// RLIMIT_RTPRIO at least `priority`.
pub fn set_fifo_priority(priority: u8) -> Result<(), String> {
    let param = libc::sched_param {
        sched_priority: priority as libc::c_int,
    };
    // SAFETY: sets the policy of the calling thread; param is a valid sched_param.
    let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    if rc != 0 {
        return Err(format!(
            "SCHED_FIFO priority {priority} not permitted: {} (needs CAP_SYS_NICE or LimitRTPRIO)",
            std::io::Error::from_raw_os_error(rc)
        ));
    }
    Ok(())
}

/// Lock all current and future pages into RAM, so no page fault hits the hot path.
pub fn lock_all_memory() -> Result<(), String> {
    // SAFETY: process-wide flag syscall.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if rc != 0 {
        return Err(format!(
            "mlockall failed: {} (needs CAP_IPC_LOCK or LimitMEMLOCK=infinity)",
            std::io::Error::last_os_error()
        ));
    }
    Ok(())
}

/// Keep freed heap memory in the process instead of returning it to the kernel, as the
/// Linux real-time HOWTO sets up an application: glibc's malloc otherwise serves large
/// blocks (above its adaptive threshold) with mmap and gives them back with munmap, and trims
/// each arena's top, so a buffer freed and allocated again every frame comes back as fresh
/// pages, each one a page fault that zeroes 4 KiB. With trimming and mmap'd chunks off, those
/// pages stay mapped (and locked, with [`lock_all_memory`]) and are reused; the process keeps
/// its peak heap. glibc only (`mallopt`); elsewhere an error the caller reports.
pub fn retain_freed_memory() -> Result<(), String> {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only changes malloc's process-wide tunables; 1 means accepted.
        let (trim, mmap) = unsafe {
            (
                libc::mallopt(libc::M_TRIM_THRESHOLD, -1),
                libc::mallopt(libc::M_MMAP_MAX, 0),
            )
        };
        if trim != 1 || mmap != 1 {
            return Err(format!(
                "mallopt refused M_TRIM_THRESHOLD = -1 ({trim}) or M_MMAP_MAX = 0 ({mmap})"
            ));
        }
        Ok(())
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        Err(
            "pipeline.retain_freed_memory needs glibc's malloc (mallopt); freed memory may be \
             returned to the kernel and faulted in again"
                .into(),
        )
    }
}

/// Linux's PM QoS CPU latency device: a process that writes a latency in microseconds (a
/// native-endian i32) and keeps the file open caps the exit latency of the idle states every
/// core may enter; closing it withdraws the request. Reading it gives the target in force.
pub const CPU_LATENCY_DEVICE: &str = "/dev/cpu_dma_latency";

/// A held PM QoS CPU latency request ([`request_cpu_latency`]); dropping it closes the device
/// and so withdraws the request.
#[derive(Debug)]
pub struct CpuLatencyRequest {
    _device: std::fs::File,
    /// The latency asked for, microseconds.
    pub latency_us: u32,
}

/// Ask the kernel to keep every core out of idle states slower than `latency_us` to leave,
/// for as long as the returned request lives. Needs write access to [`CPU_LATENCY_DEVICE`]
/// (root, or a udev rule). It does nothing on a machine without a cpuidle driver (idle is then
/// the architecture's halt, e.g. in a Firecracker VM): [`cpuidle_driver`] tells.
pub fn request_cpu_latency(latency_us: u32) -> Result<CpuLatencyRequest, String> {
    use std::io::Write;
    let value = i32::try_from(latency_us)
        .map_err(|_| format!("pipeline.cpu_latency_us = {latency_us}: above i32"))?;
    let mut device = std::fs::OpenOptions::new()
        .write(true)
        .open(CPU_LATENCY_DEVICE)
        .map_err(|e| {
            format!("pipeline.cpu_latency_us = {latency_us}: cannot open {CPU_LATENCY_DEVICE} for writing: {e} (needs root or a udev rule granting it)")
        })?;
    device.write_all(&value.to_ne_bytes()).map_err(|e| {
        format!(
            "pipeline.cpu_latency_us = {latency_us}: {CPU_LATENCY_DEVICE} refused the request: {e}"
        )
    })?;
    Ok(CpuLatencyRequest {
        _device: device,
        latency_us,
    })
}

/// The PM QoS CPU latency target in force, microseconds (the smallest request held by any
/// process; 2 000 000 000 when none is).
pub fn cpu_latency_in_force_us() -> Result<i32, String> {
    use std::io::Read;
    let mut bytes = [0u8; 4];
    std::fs::File::open(CPU_LATENCY_DEVICE)
        .and_then(|mut f| f.read_exact(&mut bytes))
        .map_err(|e| format!("cannot read {CPU_LATENCY_DEVICE}: {e}"))?;
    Ok(i32::from_ne_bytes(bytes))
}

/// The kernel's cpuidle driver (`intel_idle`, `acpi_idle`, `haltpoll`, ...), or None where
/// there is none and a PM QoS latency request changes nothing.
pub fn cpuidle_driver() -> Option<String> {
    let name = std::fs::read_to_string("/sys/devices/system/cpu/cpuidle/current_driver").ok()?;
    let name = name.trim();
    (!name.is_empty() && name != "none").then(|| name.to_string())
}

/// Page faults (minor and major) the calling thread has taken so far: each is a trip into the
/// kernel, and a minor one on fresh memory zeroes a page (~1 us here). One getrusage call,
/// ~0.25 us on this project's VM.
pub fn thread_page_faults() -> u64 {
    // SAFETY: getrusage writes into the rusage we own; RUSAGE_THREAD exists since Linux 2.6.26.
    unsafe {
        let mut usage: libc::rusage = core::mem::zeroed();
        if libc::getrusage(libc::RUSAGE_THREAD, &mut usage) != 0 {
            return 0;
        }
        (usage.ru_minflt + usage.ru_majflt) as u64
    }
}

/// CPU time of the calling thread, nanoseconds.
pub fn thread_cpu_time_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: as in now_ns.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// The per-thread allocation counters of a binary that wraps the global allocator (the
/// `dynamo` binary installs [`crate::pool_alloc::PoolAllocator`]'s). Without them, allocation
/// counts read as unknown.
#[derive(Debug, Clone, Copy)]
pub struct AllocationCounters {
    /// Allocations the calling thread made through the system allocator so far.
    pub system: fn() -> u64,
    /// Allocations the calling thread's hot-path pool served so far.
    pub pooled: fn() -> u64,
}

static ALLOC_COUNTERS: std::sync::OnceLock<AllocationCounters> = std::sync::OnceLock::new();

/// Install the per-thread allocation counters (once, at start-up).
pub fn set_allocation_counters(counters: AllocationCounters) {
    let _ = ALLOC_COUNTERS.set(counters);
}

/// Heap allocations the calling thread made through the system allocator so far, if
/// counters are installed.
#[inline]
pub fn thread_allocations() -> Option<u64> {
    ALLOC_COUNTERS.get().map(|c| (c.system)())
}

/// Allocations the calling thread's hot-path pool served so far, if counters are installed.
#[inline]
pub fn thread_pooled_allocations() -> Option<u64> {
    ALLOC_COUNTERS.get().map(|c| (c.pooled)())
}

/// How a mapping will be accessed, for [`populate_mapping_containing`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Only read (a subscriber's view of a publisher's segment).
    Read,
    /// Written (a publisher's own segment).
    Write,
}

/// Why [`populate_mapping_containing`] could not map a segment's pages (plain data: built
/// without allocating, as it may be on a stage's first frame).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PopulateError {
    /// The probe's one-page mapping could not be made (the errno; [`can_populate_shared_memory`]).
    #[error("mapping a probe page failed (errno {0})")]
    ProbeMapping(i32),
    /// `/proc/self/maps` could not be opened (the errno).
    #[error("opening /proc/self/maps failed (errno {0})")]
    MapsUnreadable(i32),
    /// No mapping of this process contains the address.
    #[error("no mapping of this process contains {0:#x}")]
    NotMapped(usize),
    /// The kernel refused the madvise (the errno; EINVAL before Linux 5.14).
    #[error("madvise(MADV_POPULATE) over {bytes} bytes failed (errno {errno}; needs Linux 5.14+)")]
    Madvise {
        /// The errno.
        errno: i32,
        /// The mapping's size.
        bytes: usize,
    },
}

/// Map every page of the memory mapping that contains `addr` now, so that no first touch of
/// it faults later: a shared-memory segment's slots are written and read in whatever order
/// the sample pool hands them out, and a slot first used after the warm-up would fault its
/// pages on the hot path (256 faults for a 1 MiB crop tensor). Under `mlockall` the kernel
/// does this already; without the privilege (this project's CI) this is what keeps the
/// faults off. `madvise(MADV_POPULATE_READ / MADV_POPULATE_WRITE)` (Linux 5.14+): it maps
/// the pages without changing their contents. Finds the mapping in `/proc/self/maps`, read
/// through a stack buffer: no heap allocation. Returns the bytes populated.
pub fn populate_mapping_containing(addr: usize, access: Access) -> Result<usize, PopulateError> {
    let (start, end) = mapping_containing(addr)?;
    populate_range(start, end, access)?;
    Ok(end - start)
}

/// Map the pages of `[start, end)`, part of one mapping of this process (page-aligned
/// `start`), as [`populate_mapping_containing`] does for a whole one: callers that must not
/// block long populate a large mapping a piece at a time.
pub fn populate_range(start: usize, end: usize, access: Access) -> Result<(), PopulateError> {
    let advice = match access {
        Access::Read => libc::MADV_POPULATE_READ,
        Access::Write => libc::MADV_POPULATE_WRITE,
    };
    // SAFETY: [start, end) lies in one mapping of this process; POPULATE only faults its
    // pages in (no content change).
    let rc = unsafe { libc::madvise(start as *mut libc::c_void, end - start, advice) };
    if rc != 0 {
        return Err(PopulateError::Madvise {
            errno: last_errno(),
            bytes: end - start,
        });
    }
    Ok(())
}

/// Whether this kernel can populate a shared mapping up front (what
/// [`populate_mapping_containing`] needs): tried on one fresh page. `dynamo doctor` reports it.
pub fn can_populate_shared_memory() -> Result<(), PopulateError> {
    // SAFETY: a fresh one-page anonymous shared mapping, unmapped below.
    let p = unsafe {
        libc::mmap(
            core::ptr::null_mut(),
            4096,
            libc::PROT_READ | libc::PROT_WRITE,
            libc::MAP_SHARED | libc::MAP_ANONYMOUS,
            -1,
            0,
        )
    };
    if p == libc::MAP_FAILED {
        return Err(PopulateError::ProbeMapping(last_errno()));
    }
    let result = populate_mapping_containing(p as usize, Access::Write).map(|_| ());
    // SAFETY: our mapping.
    unsafe { libc::munmap(p, 4096) };
    result
}

pub(crate) fn last_errno() -> i32 {
    std::io::Error::last_os_error().raw_os_error().unwrap_or(0)
}

/// The `[start, end)` of this process's mapping that contains `addr`, from `/proc/self/maps`
/// read through a stack buffer (no heap allocation).
pub fn mapping_containing(addr: usize) -> Result<(usize, usize), PopulateError> {
    // SAFETY: a NUL-terminated path; the descriptor is closed below.
    let fd = unsafe {
        libc::open(
            c"/proc/self/maps".as_ptr(),
            libc::O_RDONLY | libc::O_CLOEXEC,
        )
    };
    if fd < 0 {
        return Err(PopulateError::MapsUnreadable(last_errno()));
    }
    let mut buf = [0u8; 4096];
    let mut filled = 0;
    let mut found = None;
    loop {
        // SAFETY: reading into the unfilled tail of our buffer.
        let n = unsafe { libc::read(fd, buf[filled..].as_mut_ptr().cast(), buf.len() - filled) };
        if n <= 0 {
            break;
        }
        filled += n as usize;
        // Every complete line in the buffer; the partial last one moves to the front.
        let mut line_start = 0;
        while let Some(nl) = buf[line_start..filled].iter().position(|&b| b == b'\n') {
            if let Some(range) = maps_line_range(&buf[line_start..line_start + nl]) {
                if range.0 <= addr && addr < range.1 {
                    found = Some(range);
                }
            }
            line_start += nl + 1;
        }
        if found.is_some() {
            break;
        }
        if line_start == 0 && filled == buf.len() {
            // One line longer than the buffer (a very long path): its range is at its start;
            // keep that prefix and drop the rest of the path.
            if let Some(range) = maps_line_range(&buf[..64]) {
                if range.0 <= addr && addr < range.1 {
                    found = Some(range);
                    break;
                }
            }
            buf[..64].fill(b' ');
            filled = 64;
            continue;
        }
        buf.copy_within(line_start..filled, 0);
        filled -= line_start;
    }
    // SAFETY: our descriptor.
    unsafe { libc::close(fd) };
    found.ok_or(PopulateError::NotMapped(addr))
}

/// The address range at the start of a `/proc/<pid>/maps` line: `start-end perms ...`, hex.
fn maps_line_range(line: &[u8]) -> Option<(usize, usize)> {
    let range = line.split(|&b| b == b' ').next()?;
    let dash = range.iter().position(|&b| b == b'-')?;
    let hex = |s: &[u8]| usize::from_str_radix(std::str::from_utf8(s).ok()?, 16).ok();
    Some((hex(&range[..dash])?, hex(&range[dash + 1..])?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_lines_parse_to_their_ranges() {
        let line =
            b"7f3a1c000000-7f3a1c121000 rw-s 00000000 00:1a 1234  /dev/shm/iox2_x.publisher_data";
        assert_eq!(
            maps_line_range(line),
            Some((0x7f3a1c000000, 0x7f3a1c121000))
        );
        assert_eq!(maps_line_range(b"garbage"), None);
        assert_eq!(maps_line_range(b""), None);
    }

    #[test]
    fn a_mapping_whose_maps_line_outgrows_the_buffer_is_found() {
        // A file mapped under a ~4000-character path: its /proc/self/maps line is longer than
        // the 4 KiB read buffer, and the mapping must still be found by its range.
        let mut dir = std::env::temp_dir().join(format!("dynamo_rt_maps_{}", std::process::id()));
        let root = dir.clone();
        while dir.as_os_str().len() < 3900 {
            dir.push("d".repeat(200));
        }
        std::fs::create_dir_all(&dir).unwrap();
        // The file name pads the path to 4080 characters (PATH_MAX is 4096).
        let name_len = 4080 - dir.as_os_str().len() - 1;
        let path = dir.join("s".repeat(name_len));
        std::fs::write(&path, vec![0u8; 3 * 4096]).unwrap();
        let file = std::fs::File::open(&path).unwrap();
        use std::os::fd::AsRawFd;
        // SAFETY: a fresh read-only shared mapping of our file, unmapped below.
        let p = unsafe {
            libc::mmap(
                core::ptr::null_mut(),
                3 * 4096,
                libc::PROT_READ,
                libc::MAP_SHARED,
                file.as_raw_fd(),
                0,
            )
        };
        assert_ne!(p, libc::MAP_FAILED);
        let maps = std::fs::read_to_string("/proc/self/maps").unwrap();
        let long = maps
            .lines()
            .find(|l| l.ends_with(path.to_str().unwrap()))
            .is_some_and(|l| l.len() > 4096);
        let found = mapping_containing(p as usize + 4096 + 5);
        // SAFETY: our mapping.
        unsafe { libc::munmap(p, 3 * 4096) };
        std::fs::remove_dir_all(&root).unwrap();
        assert!(long, "the maps line is not longer than the read buffer");
        assert_eq!(found, Ok((p as usize, p as usize + 3 * 4096)));
    }

    const PAGES: usize = 64;
    const LEN: usize = PAGES * 4096;

    /// A fresh shared mapping (as iceoryx2's segments are), written page by page; returns the
    /// page faults the writes took.
    fn faults_writing_a_fresh_mapping(populate_first: bool) -> u64 {
        // SAFETY: a fresh anonymous shared mapping we own and unmap below.
        let p = unsafe {
            libc::mmap(
                core::ptr::null_mut(),
                LEN,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED | libc::MAP_ANONYMOUS,
                -1,
                0,
            )
        };
        assert_ne!(p, libc::MAP_FAILED);
        let base = p as usize;
        if populate_first {
            let populated = populate_mapping_containing(base + 5 * 4096 + 17, Access::Write)
                .expect("populate the mapping");
            assert_eq!(
                populated, LEN,
                "the whole mapping, not just the page touched"
            );
        }
        let before = thread_page_faults();
        for page in 0..PAGES {
            // SAFETY: inside our mapping.
            unsafe { core::ptr::write_volatile((base + page * 4096) as *mut u8, 1) };
        }
        let faults = thread_page_faults() - before;
        // SAFETY: our mapping.
        unsafe { libc::munmap(p, LEN) };
        faults
    }

    #[test]
    fn populating_a_fresh_shared_mapping_takes_its_faults_up_front() {
        let cold = faults_writing_a_fresh_mapping(false);
        assert!(
            cold >= PAGES as u64 / 2,
            "{cold} faults writing {PAGES} fresh pages: the counter does not see them"
        );
        if let Err(PopulateError::Madvise {
            errno: libc::EINVAL,
            ..
        }) = can_populate_shared_memory()
        {
            // A kernel before 5.14: the pipeline runs without (a `dynamo doctor` warning).
            eprintln!("skipped: this kernel has no MADV_POPULATE (Linux 5.14+)");
            return;
        }
        let populated = faults_writing_a_fresh_mapping(true);
        assert!(
            populated < 4,
            "{populated} page faults writing {PAGES} populated pages"
        );
    }
}

//! Scheduler hints for threads that answer or wait for a request.
//!
//! Linux's fair scheduler (EEVDF, since 6.6) lets a thread ask for a shorter time slice
//! (`sched_attr.sched_runtime`, honoured for normal threads since 6.12). A shorter slice gives the
//! thread an earlier virtual deadline, so when it wakes it preempts a thread running a longer
//! slice instead of waiting for that slice to end. It does not raise the thread's share of the
//! CPU, and it needs no privilege.
//!
//! poe-calib uses it in two places:
//! - the daemon's loop, solver and model writer take a short slice for their lifetime: on a
//!   machine whose cores are busy with robot processes streaming batches, a calibration's reply
//!   otherwise waits a slice (about 3 ms) at each of its hand-offs;
//! - the client library takes one while a thread waits for a request's answer ([`ShortSlice`]
//!   restores the thread's own setting when dropped); a thread streaming batches keeps its
//!   slice, so bulk work never preempts a waiting request.
//!
//! On an older kernel or another system the hint is not available and nothing changes.

use std::time::Duration;

/// The slice requested: 0.1 ms is the shortest Linux accepts.
pub const SHORT_SLICE: Duration = Duration::from_micros(100);

#[cfg(target_os = "linux")]
#[repr(C)]
#[derive(Clone, Copy, Default)]
struct SchedAttr {
    size: u32,
    policy: u32,
    flags: u64,
    nice: i32,
    priority: u32,
    runtime: u64,
    deadline: u64,
    period: u64,
}

#[cfg(target_os = "linux")]
fn get() -> Option<SchedAttr> {
    let mut a = SchedAttr::default();
    let size = std::mem::size_of::<SchedAttr>() as u32;
    // SAFETY: the kernel writes at most `size` bytes into `a`, a properly sized `sched_attr`.
    let r = unsafe {
        libc::syscall(
            libc::SYS_sched_getattr,
            0,
            &mut a as *mut SchedAttr,
            size,
            0u32,
        )
    };
    (r == 0).then_some(a)
}

#[cfg(target_os = "linux")]
fn set(a: &SchedAttr) -> bool {
    let mut a = *a;
    a.size = std::mem::size_of::<SchedAttr>() as u32;
    // SAFETY: the kernel only reads `a`, a properly sized `sched_attr`, for the calling thread.
    let r = unsafe { libc::syscall(libc::SYS_sched_setattr, 0, &a as *const SchedAttr, 0u32) };
    r == 0
}

/// Asks for [`SHORT_SLICE`] for the calling thread from now on, keeping its policy and nice
/// value. Whether the kernel took it (only normal, non-real-time threads are changed).
pub fn short_slice_for_this_thread() -> bool {
    #[cfg(target_os = "linux")]
    {
        match get() {
            // SCHED_OTHER (0) and SCHED_BATCH (3) are the fair classes.
            Some(mut a) if a.policy == 0 || a.policy == 3 => {
                a.flags = 0;
                a.runtime = SHORT_SLICE.as_nanos() as u64;
                set(&a)
            }
            _ => false,
        }
    }
    #[cfg(not(target_os = "linux"))]
    false
}

/// The calling thread's slice shortened until this guard is dropped (see the module doc).
pub struct ShortSlice {
    #[cfg(target_os = "linux")]
    before: Option<SchedAttr>,
}

impl ShortSlice {
    /// Shortens the calling thread's slice, if it is a normal thread and the kernel allows it.
    pub fn new() -> ShortSlice {
        #[cfg(target_os = "linux")]
        {
            let before = get().filter(|a| {
                (a.policy == 0 || a.policy == 3) && a.runtime != SHORT_SLICE.as_nanos() as u64
            });
            let before = before.filter(|a| {
                let mut s = *a;
                s.flags = 0;
                s.runtime = SHORT_SLICE.as_nanos() as u64;
                set(&s)
            });
            ShortSlice { before }
        }
        #[cfg(not(target_os = "linux"))]
        ShortSlice {}
    }

    /// Whether the slice was shortened (false where the kernel does not offer it).
    pub fn active(&self) -> bool {
        #[cfg(target_os = "linux")]
        return self.before.is_some();
        #[cfg(not(target_os = "linux"))]
        false
    }
}

impl Default for ShortSlice {
    fn default() -> Self {
        Self::new()
    }
}

impl Drop for ShortSlice {
    fn drop(&mut self) {
        #[cfg(target_os = "linux")]
        if let Some(a) = &self.before {
            let mut a = *a;
            a.flags = 0;
            set(&a);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(target_os = "linux")]
    #[test]
    fn a_short_slice_is_taken_and_given_back() {
        let before = get().expect("sched_getattr works on Linux");
        let guard = ShortSlice::new();
        // Custom slices for normal threads came with Linux 6.12.
        let release = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default();
        let mut v = release
            .split(['.', '-'])
            .map(|x| x.parse::<u32>().unwrap_or(0));
        let (major, minor) = (v.next().unwrap_or(0), v.next().unwrap_or(0));
        if (major, minor) >= (6, 12) {
            assert!(guard.active(), "Linux {release} offers custom slices");
        }
        if guard.active() {
            assert_eq!(
                get().unwrap().runtime,
                SHORT_SLICE.as_nanos() as u64,
                "the kernel reports the slice asked for"
            );
            assert_eq!(get().unwrap().nice, before.nice, "the nice value is kept");
        }
        drop(guard);
        let after = get().unwrap();
        assert_eq!(
            after.runtime, before.runtime,
            "the thread's own slice is back"
        );
        assert_eq!(after.nice, before.nice);
        assert_eq!(after.policy, before.policy);
    }
}

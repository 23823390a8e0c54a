//! Waiting on an iceoryx2 listener with the precision the caller asked for, and without
//! stalling when a notification arrives ahead of the sample it announces.
//!
//! - **Precision.** iceoryx2's `Listener::timed_wait` sets a socket receive timeout, which the
//!   kernel rounds up to its tick: on a kernel with HZ=250 a 1 ms wait sleeps about 8 ms.
//!   [`wait`] polls the listener's descriptor with `ppoll(2)`, whose timeout is a high-resolution
//!   timer (a 1 ms wait takes about 1.07 ms), then takes what arrived without blocking; waits of
//!   [`LONG_WAIT`] or more, where the rounding does not matter, are iceoryx2's own.
//! - **Signals.** A wait that a signal interrupts (`EINTR`) is a spurious wake-up: the caller
//!   looks for work and waits again, as after any wake-up.
//! - **Order.** Locally a notification is sent after its sample, so a wake-up always finds the
//!   sample. Through the iceoryx2 Zenoh link it need not: the link moves a cycle's samples, then
//!   its notifications, so a notification that reached it after the samples were moved is
//!   delivered one cycle ahead of its sample. A loop that then sleeps its long interval stalls
//!   for it. A [`Waiter`] looks again a few times, 1 ms apart, after every wake-up before it
//!   sleeps long, which costs a few empty passes per wake-up and no latency (a notification
//!   still ends each short wait at once). It does so only where a link runs in the namespace
//!   ([`Waiter::new`]): on a machine whose cores are busy, 32 robot processes that each wake a
//!   few more times per acknowledgement slow everyone's local round trips.

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::FileDescriptorBased;
use iceoryx2::service::Service;
use std::time::Duration;

/// Waits at least this long use iceoryx2's own `timed_wait` (one system call, where the
/// precise wait takes three).
pub const LONG_WAIT: Duration = Duration::from_millis(50);

/// How long a [`Waiter`] waits at most while it looks again after a wake-up.
pub const RECHECK: Duration = Duration::from_millis(1);

/// How many times a [`Waiter`] looks again after a wake-up before it sleeps its long interval:
/// the sample a notification overtook is one link cycle (about a millisecond) behind it.
pub const RECHECKS: u8 = 8;

/// Waits until `listener` is notified or `timeout` passes, and takes every notification that
/// arrived. Returns whether one did; a signal ends the wait as a spurious wake-up (`false`).
/// A wait shorter than [`LONG_WAIT`] is as precise as the kernel's high-resolution timers.
pub fn wait<S: Service>(listener: &Listener<S>, timeout: Duration) -> bool
where
    Listener<S>: FileDescriptorBased,
{
    if timeout >= LONG_WAIT {
        // One blocking receive: the tick's rounding (under 8 ms) matters little here.
        let mut any = false;
        let _ = listener.timed_wait(|_| any = true, timeout);
        return any;
    }
    // Take what is pending first. Besides the early return, this resets the listener's
    // coalescing state: a notifier that finds the listener already "notified" writes nothing to
    // its socket, and a drain racing with a notifier can leave that state set with the socket
    // empty. Polling the descriptor then would sleep through every later notification, where
    // iceoryx2's own waits look at the state first.
    let mut any = false;
    let _ = listener.try_wait(|_| any = true);
    if any {
        return true;
    }
    // SAFETY: the descriptor is only read for this call, while `listener` keeps it open.
    let fd = unsafe { listener.file_descriptor().native_handle() };
    let mut p = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    let ts = libc::timespec {
        tv_sec: timeout.as_secs().min(libc::time_t::MAX as u64) as libc::time_t,
        tv_nsec: timeout.subsec_nanos() as libc::c_long,
    };
    // SAFETY: `p` is one valid pollfd and `ts` a valid timespec for the duration of the call;
    // a null signal mask leaves the thread's mask as it is.
    let ready = unsafe { libc::ppoll(&mut p, 1, &ts, std::ptr::null()) };
    if ready > 0 {
        let _ = listener.try_wait(|_| any = true);
    }
    any
}

/// A loop's idle wait that looks again shortly after a wake-up (see the module doc).
#[derive(Debug, Default)]
pub struct Waiter {
    /// Whether it looks again after a wake-up at all.
    recheck: bool,
    /// Short waits left before the next long one.
    rechecks: u8,
}

impl Waiter {
    /// A waiter that looks again after a wake-up if `recheck` (a link runs in the namespace:
    /// [`crate::wire::Namespace::link_running`]), and sleeps long on its first idle wait.
    pub fn new(recheck: bool) -> Self {
        Waiter {
            recheck,
            rechecks: 0,
        }
    }

    /// Turns looking again after a wake-up on or off (a link started or stopped).
    pub fn set_recheck(&mut self, recheck: bool) {
        self.recheck = recheck;
        if !recheck {
            self.rechecks = 0;
        }
    }

    /// The loop found nothing to do: waits for a notification, at most `timeout`, or at most
    /// [`RECHECK`] while it is still looking again after a wake-up. Returns whether a
    /// notification arrived.
    pub fn idle<S: Service>(&mut self, listener: &Listener<S>, timeout: Duration) -> bool
    where
        Listener<S>: FileDescriptorBased,
    {
        let limit = if self.rechecks > 0 {
            self.rechecks -= 1;
            timeout.min(RECHECK)
        } else {
            timeout
        };
        let woken = wait(listener, limit);
        if woken {
            self.woken();
        }
        woken
    }

    /// A notification was taken elsewhere (a loop's non-blocking `try_wait`): look again
    /// shortly if the pass it started finds nothing.
    pub fn woken(&mut self) {
        if self.recheck {
            self.rechecks = RECHECKS;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::Namespace;
    use iceoryx2::prelude::*;
    use std::time::Instant;

    #[test]
    fn short_waits_are_short_notifications_end_them_and_rechecks_follow_a_wake_up() {
        let ns = Namespace::new(&format!("wait-test-{}", std::process::id())).unwrap();
        ns.remove_leftovers();
        let node = NodeBuilder::new()
            .config(&ns.config().unwrap())
            .create::<ipc_threadsafe::Service>()
            .unwrap();
        let ev = node
            .service_builder(&"poe-wait-test".try_into().unwrap())
            .event()
            .create()
            .unwrap();
        let listener = ev.listener_builder().create().unwrap();
        let notifier = ev.notifier_builder().create().unwrap();

        // A 2 ms wait with nothing sent lasts at least 2 ms (bounded loosely above: this
        // machine may be loaded; the precision is measured in the link's benchmark).
        let t = Instant::now();
        assert!(!wait(&listener, Duration::from_millis(2)));
        let e = t.elapsed();
        assert!(e >= Duration::from_millis(2), "{e:?}");
        assert!(e < Duration::from_millis(500), "{e:?}");

        // A notification sent before the wait ends it at once, and is taken.
        notifier.notify().unwrap();
        assert!(wait(&listener, Duration::from_secs(5)));
        assert!(
            !wait(&listener, Duration::ZERO),
            "the notification was not taken"
        );

        // After a wake-up the waiter looks again RECHECKS times with short waits, then long.
        // Without a link, it sleeps long after a wake-up too.
        let mut w = Waiter::new(false);
        notifier.notify().unwrap();
        assert!(w.idle(&listener, Duration::from_secs(60)));
        assert_eq!(w.rechecks, 0);
        let mut w = Waiter::new(true);
        notifier.notify().unwrap();
        assert!(w.idle(&listener, Duration::from_secs(60)));
        let t = Instant::now();
        for _ in 0..RECHECKS {
            assert!(!w.idle(&listener, Duration::from_secs(60)));
        }
        assert!(t.elapsed() < Duration::from_secs(30), "{:?}", t.elapsed());
        assert_eq!(w.rechecks, 0);
        // The next wait is long, and a notification from another thread ends it.
        let t = Instant::now();
        let sender = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(50));
            notifier.notify().unwrap();
            notifier
        });
        assert!(w.idle(&listener, Duration::from_secs(60)));
        let e = t.elapsed();
        assert!(e >= Duration::from_millis(50), "{e:?}");
        assert!(e < Duration::from_secs(30), "{e:?}");
        assert_eq!(w.rechecks, RECHECKS);
        drop(sender.join().unwrap());
        drop((listener, ev, node));
        ns.remove_leftovers();
    }
}

//! SIGINT and SIGTERM as a flag every loop can read, kept beside iceoryx2's own handling, and
//! [`Stop`], the handle a caller stops a loop with.

/// A request to stop that the holder of a handle makes: a test stopping a server, actor or
/// learner loop it runs in a thread, or a program that embeds one. Each entry point takes one and
/// gives it to its [`super::Transport`], whose `termination_requested` (read by every loop) is
/// true once a signal came or the handle was used. Clones share the request.
#[derive(Debug, Clone, Default)]
pub struct Stop(std::sync::Arc<std::sync::atomic::AtomicBool>);

impl Stop {
    /// A handle nothing has requested a stop through yet (signals still stop the loop).
    pub fn new() -> Self {
        Self::default()
    }

    /// Asks every loop that reads this handle to stop, at its next turn.
    pub fn request(&self) {
        self.0.store(true, std::sync::atomic::Ordering::Relaxed);
    }

    /// Whether [`Stop::request`] was called on this handle or a clone of it.
    pub fn requested(&self) -> bool {
        self.0.load(std::sync::atomic::Ordering::Relaxed)
    }
}

/// Set once a termination request was seen (iceoryx2 hands each signal out only once).
pub(super) static TERMINATION_REQUESTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
/// The SIGINT / SIGTERM handlers installed before ours (iceoryx2's), and whether they take siginfo.
static PREVIOUS_HANDLERS: [std::sync::atomic::AtomicUsize; 2] = [std::sync::atomic::AtomicUsize::new(0), std::sync::atomic::AtomicUsize::new(0)];
static PREVIOUS_SIGINFO: [std::sync::atomic::AtomicBool; 2] = [std::sync::atomic::AtomicBool::new(false), std::sync::atomic::AtomicBool::new(false)];

extern "C" fn on_termination(signal: libc::c_int) {
    TERMINATION_REQUESTED.store(true, std::sync::atomic::Ordering::Relaxed);
    let i = usize::from(signal == libc::SIGTERM);
    let previous = PREVIOUS_HANDLERS[i].load(std::sync::atomic::Ordering::Relaxed);
    if previous != libc::SIG_DFL && previous != libc::SIG_IGN && previous != 0 {
        // SAFETY: `previous` is the handler sigaction reported for this signal, with its arity.
        unsafe {
            if PREVIOUS_SIGINFO[i].load(std::sync::atomic::Ordering::Relaxed) {
                let f: extern "C" fn(libc::c_int, *mut libc::siginfo_t, *mut libc::c_void) = std::mem::transmute(previous);
                f(signal, std::ptr::null_mut(), std::ptr::null_mut());
            } else {
                let f: extern "C" fn(libc::c_int) = std::mem::transmute(previous);
                f(signal);
            }
        }
    }
}

/// Remembers SIGINT / SIGTERM in [`TERMINATION_REQUESTED`] from the signal handler itself, then
/// calls iceoryx2's handler. iceoryx2 keeps only the last signal and hands it to whichever of its
/// calls asks first (a wait interrupted by the signal may consume it), so a loop that checks
/// [`Transport::termination_requested`] could otherwise miss a Ctrl-C.
pub(super) fn install_termination_flag() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        for (i, signal) in [libc::SIGINT, libc::SIGTERM].into_iter().enumerate() {
            // SAFETY: plain sigaction calls with zeroed, then filled, structs.
            unsafe {
                let mut old: libc::sigaction = std::mem::zeroed();
                libc::sigaction(signal, std::ptr::null(), &mut old);
                PREVIOUS_HANDLERS[i].store(old.sa_sigaction, std::sync::atomic::Ordering::Relaxed);
                PREVIOUS_SIGINFO[i].store(old.sa_flags & libc::SA_SIGINFO != 0, std::sync::atomic::Ordering::Relaxed);
                let mut new: libc::sigaction = std::mem::zeroed();
                new.sa_sigaction = on_termination as extern "C" fn(libc::c_int) as usize;
                new.sa_flags = old.sa_flags & !libc::SA_SIGINFO;
                libc::sigemptyset(&mut new.sa_mask);
                libc::sigaction(signal, &new, std::ptr::null_mut());
            }
        }
    });
}

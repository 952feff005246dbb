//! SIGTERM and SIGINT (Ctrl-C) for long runs: the two as one stream inside a tokio
//! runtime ([`Signals`], `harl serve`'s drain), and a watcher thread that hands each
//! one to a handler ([`watch`]: `harl batch`'s clean-up, `harl-train`'s checkpoint).

/// The process's SIGTERM and SIGINT, listened for from [`Signals::new`] on.
pub struct Signals {
    #[cfg(unix)]
    term: tokio::signal::unix::Signal,
    #[cfg(unix)]
    int: tokio::signal::unix::Signal,
}

impl Signals {
    /// Starts listening (inside a tokio runtime with its I/O driver enabled).
    pub fn new() -> std::io::Result<Self> {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            Ok(Self {
                term: signal(SignalKind::terminate())?,
                int: signal(SignalKind::interrupt())?,
            })
        }
        #[cfg(not(unix))]
        Ok(Self {})
    }

    /// Waits for the next of either; false when none can come any more.
    pub async fn next(&mut self) -> bool {
        #[cfg(unix)]
        {
            tokio::select! {
                r = self.term.recv() => r.is_some(),
                r = self.int.recv() => r.is_some(),
            }
        }
        #[cfg(not(unix))]
        tokio::signal::ctrl_c().await.is_ok()
    }
}

/// Calls `on_signal(n)` at the n-th SIGTERM or SIGINT (from 1), on a thread named
/// `name` with a one-thread tokio runtime of its own. Installing replaces the signals'
/// default action (the process is no longer killed by them). Err when the thread
/// cannot start; where the signals cannot be listened for, the handler is never called.
pub fn watch(name: &str, mut on_signal: impl FnMut(u32) + Send + 'static) -> std::io::Result<()> {
    std::thread::Builder::new()
        .name(name.to_string())
        .spawn(move || {
            let Ok(rt) = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            else {
                return;
            };
            rt.block_on(async {
                let Ok(mut signals) = Signals::new() else {
                    return;
                };
                let mut n = 0;
                while signals.next().await {
                    n += 1;
                    on_signal(n);
                }
            });
        })
        .map(|_| ())
}

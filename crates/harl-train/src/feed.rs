//! A shuffle buffer fed by a reader thread. The encoder's pretraining and the UNet's
//! training both read their frames this way: a thread reads the logs pass after pass
//! into a bounded channel, the buffer keeps at most `capacity` of them, each step swaps
//! a few fresh ones into random slots, and batches are drawn from the buffer, so memory
//! stays bounded whatever the data's size. When a whole pass fits in the buffer the
//! thread stops and the buffer is the data.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, sync_channel};

use harl::sim::rng::Rng;

use crate::fit::FitError;

enum Msg<T> {
    Item(T),
    PassEnd,
    Failed(FitError),
}

/// Items held for drawing, and the thread that brings fresh ones.
pub struct Shuffled<T> {
    items: Vec<T>,
    source: Option<Receiver<Msg<T>>>,
    stop: Arc<AtomicBool>,
    read: u64,
}

impl<T: Send + 'static> Shuffled<T> {
    /// Starts the thread `name`, which runs `pass` again and again: one pass over the
    /// data, handing each item to its argument, which answers false once nobody
    /// listens any more (the pass should then end). `channel` items wait in the
    /// channel at most. Then fills the buffer with up to `capacity` items, telling
    /// `filling` the count after each. A pass that yields nothing fails with
    /// `empty()`; a pass's error fails the fill, or the [`Shuffled::refresh`] that
    /// meets it.
    pub fn fill(
        name: &str,
        channel: usize,
        capacity: usize,
        mut pass: impl FnMut(&mut dyn FnMut(T) -> bool) -> Result<(), FitError> + Send + 'static,
        empty: impl FnOnce() -> FitError,
        filling: &mut dyn FnMut(usize),
    ) -> Result<Self, FitError> {
        let (tx, rx) = sync_channel::<Msg<T>>(channel);
        let stop = Arc::new(AtomicBool::new(false));
        let stopped = stop.clone();
        std::thread::Builder::new()
            .name(name.into())
            .spawn(move || {
                loop {
                    let mut sent = 0u64;
                    let result = pass(&mut |item| {
                        if stopped.load(Ordering::Relaxed) {
                            return false;
                        }
                        sent += 1;
                        let open = tx.send(Msg::Item(item)).is_ok();
                        if !open {
                            stopped.store(true, Ordering::Relaxed);
                        }
                        open
                    });
                    if let Err(e) = result {
                        let _ = tx.send(Msg::Failed(e));
                        return;
                    }
                    if stopped.load(Ordering::Relaxed)
                        || tx.send(Msg::PassEnd).is_err()
                        || sent == 0
                    {
                        return;
                    }
                }
            })
            .map_err(|e| FitError::Io(format!("cannot start the {name} thread: {e}")))?;
        let mut feed = Self {
            items: Vec::with_capacity(capacity),
            source: Some(rx),
            stop,
            read: 0,
        };
        while feed.items.len() < capacity {
            match feed.next()? {
                Some(item) => {
                    feed.items.push(item);
                    feed.read += 1;
                    filling(feed.items.len());
                }
                None if feed.items.is_empty() => return Err(empty()),
                None => {
                    // The whole data fits: no more reading.
                    feed.close();
                    break;
                }
            }
        }
        Ok(feed)
    }

    /// The next item from the thread; None at the end of a pass.
    fn next(&self) -> Result<Option<T>, FitError> {
        let Some(rx) = &self.source else {
            return Ok(None);
        };
        match rx.recv() {
            Ok(Msg::Item(item)) => Ok(Some(item)),
            Ok(Msg::PassEnd) => Ok(None),
            Ok(Msg::Failed(e)) => Err(e),
            Err(_) => Err(FitError::Io("the frame reader stopped".into())),
        }
    }

    /// Swaps up to `fresh` items from the thread into random slots (none when the
    /// buffer holds the whole data); a pass's end counts as one of them.
    pub fn refresh(&mut self, fresh: usize, rng: &mut Rng) -> Result<(), FitError> {
        if self.source.is_none() {
            return Ok(());
        }
        for _ in 0..fresh {
            if let Some(item) = self.next()? {
                let slot = rng.below(self.items.len());
                self.items[slot] = item;
                self.read += 1;
            }
        }
        Ok(())
    }

    /// A random item of the buffer.
    pub fn pick(&self, rng: &mut Rng) -> &T {
        &self.items[rng.below(self.items.len())]
    }

    /// Items read from the thread so far.
    pub fn read(&self) -> u64 {
        self.read
    }
}

impl<T> Shuffled<T> {
    /// Stops the thread and drops what waits in the channel.
    fn close(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        self.source = None;
    }
}

impl<T> Drop for Shuffled<T> {
    fn drop(&mut self) {
        self.close();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn numbers(n: u32) -> impl FnMut(&mut dyn FnMut(u32) -> bool) -> Result<(), FitError> {
        move |send| {
            for i in 0..n {
                if !send(i) {
                    break;
                }
            }
            Ok(())
        }
    }

    fn empty() -> FitError {
        FitError::Input("nothing".into())
    }

    #[test]
    fn data_that_fits_is_held_whole_and_read_once() {
        let mut sizes = Vec::new();
        let mut feed =
            Shuffled::fill("t", 4, 10, numbers(6), empty, &mut |n| sizes.push(n)).expect("fill");
        assert_eq!(sizes, [1, 2, 3, 4, 5, 6]);
        let mut rng = Rng::new(1);
        feed.refresh(5, &mut rng).expect("refresh");
        assert_eq!(feed.read(), 6, "nothing more is read once the data fits");
        let mut seen: Vec<u32> = (0..200).map(|_| *feed.pick(&mut rng)).collect();
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen, (0..6).collect::<Vec<_>>());
    }

    #[test]
    fn a_larger_stream_is_sampled_pass_after_pass() {
        let mut feed = Shuffled::fill("t", 2, 4, numbers(7), empty, &mut |_| ()).expect("fill");
        assert_eq!(feed.read(), 4);
        let mut rng = Rng::new(2);
        // Three more of the first pass, its end, then the second pass from 0.
        for _ in 0..6 {
            feed.refresh(2, &mut rng).expect("refresh");
        }
        assert_eq!(feed.read(), 4 + 3 + 7);
        let held: Vec<u32> = feed.items.clone();
        assert_eq!(held.len(), 4);
        assert!(held.iter().all(|&i| i < 7), "{held:?}");
    }

    #[test]
    fn no_data_and_a_failing_pass_are_errors() {
        let none = Shuffled::fill("t", 2, 4, numbers(0), empty, &mut |_| ());
        assert!(matches!(none, Err(FitError::Input(m)) if m == "nothing"));
        let mut first = true;
        let failing = move |send: &mut dyn FnMut(u32) -> bool| {
            if first {
                first = false;
                for i in 0..3 {
                    send(i);
                }
                Ok(())
            } else {
                Err(FitError::Input("log.mcap: truncated".into()))
            }
        };
        let mut feed = Shuffled::fill("t", 8, 2, failing, empty, &mut |_| ()).expect("fill");
        let mut rng = Rng::new(3);
        let err = (0..4)
            .map(|_| feed.refresh(1, &mut rng))
            .find_map(Result::err)
            .expect("the second pass fails");
        assert!(matches!(err, FitError::Input(m) if m == "log.mcap: truncated"));
    }
}

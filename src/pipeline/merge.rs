//! Where harl's own messages go among the input's records: decided by the data alone,
//! so the same input and configuration give the same output bytes however the stages'
//! threads are scheduled.
//!
//! Two streams reach the writer: the input's records in file order (the reader's
//! copies) and, later, what harl writes for each camera frame (its semantic map,
//! annotations and label) in log-time order, each frame closed by a done marker, labelled
//! or not. The rule: a frame's messages go right before the first copy that follows a
//! copy holding a camera message later than the frame. For a log whose camera messages
//! are in time order that is right after the record or chunk holding the frame, or,
//! for the last frame of a chunk, after the chunk that follows it; frames after the last
//! copy that qualifies go at the end. A copy is written once every frame before the
//! camera time so far is known: frames are done in log-time order, so a frame at or
//! after that time being done says so, as does harl having nothing more to write.
//!
//! Copies wait in memory meanwhile, as many as the reader runs ahead of the risk
//! stage, which the pipeline's bounded channels limit; records after the last camera
//! frame, or in a gap between frames, wait for no frame.

use std::collections::VecDeque;

/// What goes to the output next.
#[derive(Debug, PartialEq)]
pub(super) enum Out<C, H> {
    /// A record of the input.
    Copy(C),
    /// One of harl's messages.
    Own(H),
}

/// Holds copies and frames until their place is known.
pub(super) struct Merge<C, H> {
    /// Copies not yet written, each with the latest camera log time inside it.
    copies: VecDeque<(C, Option<u64>)>,
    /// Done frames not yet written: log time and messages.
    frames: VecDeque<(u64, Vec<H>)>,
    /// Messages of the frame not yet done.
    open: Vec<H>,
    /// The latest camera log time among the copies written.
    high: Option<u64>,
    /// The latest log time of a done frame.
    done: Option<u64>,
    /// No more frames will come.
    ended: bool,
    /// No copies will come (a sidecar): frames go out as they are done.
    alone: bool,
}

impl<C, H> Default for Merge<C, H> {
    fn default() -> Self {
        Self {
            copies: VecDeque::new(),
            frames: VecDeque::new(),
            open: Vec::new(),
            high: None,
            done: None,
            ended: false,
            alone: false,
        }
    }
}

impl<C, H> Merge<C, H> {
    /// A merge for a run that copies no input record: frames are written as done.
    pub fn alone() -> Self {
        Self {
            alone: true,
            ..Self::default()
        }
    }

    /// A record of the input, after those before it; `camera` is the latest log time
    /// of the camera messages inside it, if any.
    pub fn copy(&mut self, item: C, camera: Option<u64>) {
        self.copies.push_back((item, camera));
    }

    /// One of harl's messages for the frame being done.
    pub fn own(&mut self, item: H) {
        self.open.push(item);
    }

    /// The frame at `log_time` is done (labelled or not): its messages came before.
    pub fn frame_done(&mut self, log_time: u64) {
        let messages = std::mem::take(&mut self.open);
        self.done = self.done.max(Some(log_time));
        self.frames.push_back((log_time, messages));
    }

    /// No frame will follow.
    pub fn end_frames(&mut self) {
        self.ended = true;
    }

    /// Hands out, in output order, everything whose place is known.
    pub fn drain<E>(&mut self, emit: &mut impl FnMut(Out<C, H>) -> Result<(), E>) -> Result<(), E> {
        loop {
            // Frames before the camera time so far go before the next copy, whichever
            // it is: out now, so they do not pile up while that copy waits.
            while let Some((t, _)) = self.frames.front() {
                if !self.alone && self.high.is_none_or(|m| *t >= m) {
                    break;
                }
                self.emit_front_frame(emit)?;
            }
            if self.copies.is_empty() {
                return Ok(());
            }
            // The next copy waits until no more frames before the camera time so far
            // can come: a frame at or after it is done (frames are done in time order).
            if let Some(m) = self.high
                && !self.ended
                && self.done.is_none_or(|d| d < m)
            {
                return Ok(());
            }
            let (item, camera) = self.copies.pop_front().expect("a front copy");
            emit(Out::Copy(item))?;
            self.high = self.high.max(camera);
        }
    }

    /// Hands out everything left: the copies, then the frames after the last of them.
    pub fn finish<E>(mut self, emit: &mut impl FnMut(Out<C, H>) -> Result<(), E>) -> Result<(), E> {
        self.ended = true;
        self.drain(emit)?;
        while !self.frames.is_empty() {
            self.emit_front_frame(emit)?;
        }
        for h in self.open.drain(..) {
            emit(Out::Own(h))?;
        }
        Ok(())
    }

    /// The messages of the oldest frame not yet written, if any.
    fn emit_front_frame<E>(
        &mut self,
        emit: &mut impl FnMut(Out<C, H>) -> Result<(), E>,
    ) -> Result<(), E> {
        for h in self.frames.pop_front().map(|(_, m)| m).unwrap_or_default() {
            emit(Out::Own(h))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    type Output = Vec<Out<&'static str, &'static str>>;

    fn drain(m: &mut Merge<&'static str, &'static str>, out: &mut Output) {
        m.drain(&mut |o| -> Result<(), ()> {
            out.push(o);
            Ok(())
        })
        .unwrap();
    }

    fn finish(m: Merge<&'static str, &'static str>, out: &mut Output) {
        m.finish(&mut |o| -> Result<(), ()> {
            out.push(o);
            Ok(())
        })
        .unwrap();
    }

    /// Feeds `events` in order, draining after each, and returns the output.
    fn run(events: &[Ev]) -> Output {
        let mut m = Merge::default();
        let mut out = Vec::new();
        for e in events {
            match *e {
                Ev::Copy(c, t) => m.copy(c, t),
                Ev::Own(h) => m.own(h),
                Ev::Done(t) => m.frame_done(t),
                Ev::End => m.end_frames(),
            }
            drain(&mut m, &mut out);
        }
        finish(m, &mut out);
        out
    }

    #[derive(Clone, Copy)]
    enum Ev {
        Copy(&'static str, Option<u64>),
        Own(&'static str),
        Done(u64),
        End,
    }
    use Ev::*;

    fn names(out: &[Out<&'static str, &'static str>]) -> Vec<&'static str> {
        out.iter()
            .map(|o| match o {
                Out::Copy(c) => *c,
                Out::Own(h) => *h,
            })
            .collect()
    }

    /// Every interleaving of the two streams that keeps each in order.
    fn interleavings(a: &[Ev], b: &[Ev]) -> Vec<Vec<Ev>> {
        if a.is_empty() || b.is_empty() {
            return vec![[a, b].concat()];
        }
        let mut all = Vec::new();
        for mut rest in interleavings(&a[1..], b) {
            rest.insert(0, a[0]);
            all.push(rest);
        }
        for mut rest in interleavings(a, &b[1..]) {
            rest.insert(0, b[0]);
            all.push(rest);
        }
        all
    }

    #[test]
    fn frames_follow_the_copy_after_them_however_the_streams_interleave() {
        let copies = [
            Copy("header", None),
            Copy("chunk1", Some(10)),
            Copy("chunk2", Some(30)),
            Copy("imu", None),
            Copy("chunk3", Some(40)),
            Copy("meta", None),
        ];
        // Frame 20 was skipped (done, nothing written); 50 is in no copy (late).
        let frames = [
            Own("s10"),
            Own("l10"),
            Done(10),
            Done(20),
            Own("l30"),
            Done(30),
            Own("l40"),
            Done(40),
            Own("l50"),
            Done(50),
            End,
        ];
        let all = interleavings(&copies, &frames);
        assert!(all.len() > 1000, "{} interleavings", all.len());
        let want = [
            "header", "chunk1", "chunk2", "s10", "l10", "imu", "chunk3", "l30", "meta", "l40",
            "l50",
        ];
        for events in &all {
            assert_eq!(names(&run(events)), want);
        }
    }

    #[test]
    fn frames_sharing_a_time_are_placed_by_the_data() {
        let copies = [
            Copy("c1", Some(10)),
            Copy("c2", Some(10)),
            Copy("c3", Some(20)),
            Copy("c4", None),
        ];
        let frames = [Own("a"), Done(10), Own("b"), Done(10), Own("c"), Done(20)];
        let want = ["c1", "c2", "c3", "a", "b", "c4", "c"];
        for events in interleavings(&copies, &frames) {
            assert_eq!(names(&run(&events)), want);
        }
    }

    #[test]
    fn a_copy_waits_for_the_frames_before_it_and_not_longer() {
        let mut m: Merge<&str, &str> = Merge::default();
        let mut out = Vec::new();
        m.copy("c1", Some(10));
        m.copy("c2", Some(20));
        m.copy("c3", None);
        drain(&mut m, &mut out);
        // c2 waits until a frame at or after 10 is done.
        m.own("l10");
        drain(&mut m, &mut out);
        assert_eq!(names(&out), ["c1"]);
        m.frame_done(10);
        drain(&mut m, &mut out);
        // The frame at 10 goes before c3, which waits for a frame at or after 20.
        assert_eq!(names(&out), ["c1", "c2", "l10"]);
        m.own("l20");
        m.frame_done(20);
        drain(&mut m, &mut out);
        assert_eq!(names(&out), ["c1", "c2", "l10", "c3"]);
    }

    #[test]
    fn records_before_any_frame_and_after_the_last_one_do_not_wait() {
        let mut m: Merge<&str, &str> = Merge::default();
        let mut out = Vec::new();
        m.copy("header", None);
        m.copy("schema", None);
        drain(&mut m, &mut out);
        assert_eq!(names(&out), ["header", "schema"]);
        m.copy("frame", Some(5));
        m.own("l5");
        m.frame_done(5);
        m.copy("tail1", None);
        m.copy("tail2", None);
        drain(&mut m, &mut out);
        assert_eq!(names(&out), ["header", "schema", "frame", "tail1", "tail2"]);
        finish(m, &mut out);
        assert_eq!(
            names(&out),
            ["header", "schema", "frame", "tail1", "tail2", "l5"]
        );
    }

    #[test]
    fn frames_do_not_wait_for_a_copy_they_go_before_or_in_a_sidecar() {
        let mut m: Merge<&str, &str> = Merge::default();
        let mut out = Vec::new();
        m.copy("c1", Some(10));
        m.copy("c2", Some(20));
        for (t, l) in [(10, "l10"), (20, "l20"), (30, "l30")] {
            m.own(l);
            m.frame_done(t);
        }
        drain(&mut m, &mut out);
        // l10 is due before whatever copy comes next; l20 and l30 wait for one.
        assert_eq!(names(&out), ["c1", "c2", "l10"]);

        let mut m: Merge<&str, &str> = Merge::alone();
        let mut out = Vec::new();
        m.own("l10");
        m.frame_done(10);
        drain(&mut m, &mut out);
        assert_eq!(names(&out), ["l10"]);
    }
}

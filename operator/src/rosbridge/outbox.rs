//! Per-client outbound queue: bounded, newest wins, with rosbridge's `throttle_rate` and
//! `queue_length` applied per topic.
//!
//! The feedback side only ever pushes (never waits), so a slow client cannot slow Zenoh or the
//! other clients: when a topic's queue is full the oldest message of that topic is dropped.
//! The client's writer task pops what is due with [`Outbox::pop_ready`]; time is passed in, so
//! the throttling is tested without clocks. Control messages (status, service responses) have
//! their own bounded queue and go first.

use std::collections::{HashMap, VecDeque};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What the writer should do next.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Next {
    /// Send this text now.
    Send(Arc<str>),
    /// Nothing is due before this instant.
    WaitUntil(Instant),
    /// Nothing queued.
    Idle,
}

#[derive(Debug)]
struct TopicQueue {
    throttle: Duration,
    cap: usize,
    msgs: VecDeque<(u64, Arc<str>)>,
    last_sent: Option<Instant>,
}

impl TopicQueue {
    fn due(&self) -> Option<Instant> {
        self.last_sent.map(|t| t + self.throttle)
    }
}

/// One client's outbound queues.
#[derive(Debug)]
pub struct Outbox {
    control: VecDeque<Arc<str>>,
    control_cap: usize,
    default_queue: usize,
    topics: HashMap<String, TopicQueue>,
    next_seq: u64,
    /// Messages dropped because a queue was full.
    pub dropped: u64,
}

impl Outbox {
    /// An empty outbox. `default_queue` is used for subscriptions with `queue_length` 0;
    /// `control_cap` bounds the status / service-response queue.
    pub fn new(default_queue: usize, control_cap: usize) -> Self {
        Self {
            control: VecDeque::new(),
            control_cap: control_cap.max(1),
            default_queue: default_queue.max(1),
            topics: HashMap::new(),
            next_seq: 0,
            dropped: 0,
        }
    }

    /// Queues a control message (dropping the oldest control message if full).
    pub fn push_control(&mut self, text: Arc<str>) {
        if self.control.len() >= self.control_cap {
            self.control.pop_front();
            self.dropped += 1;
        }
        self.control.push_back(text);
    }

    /// Starts or reconfigures the subscription to `topic`. Queued messages are kept (trimmed).
    pub fn subscribe(&mut self, topic: &str, throttle_ms: u64, queue_length: usize) {
        let cap = if queue_length == 0 {
            self.default_queue
        } else {
            queue_length.min(1024)
        };
        let q = self
            .topics
            .entry(topic.to_owned())
            .or_insert_with(|| TopicQueue {
                throttle: Duration::ZERO,
                cap,
                msgs: VecDeque::new(),
                last_sent: None,
            });
        q.throttle = Duration::from_millis(throttle_ms);
        q.cap = cap;
        while q.msgs.len() > q.cap {
            q.msgs.pop_front();
            self.dropped += 1;
        }
    }

    /// Ends the subscription to `topic`, discarding what is queued.
    pub fn unsubscribe(&mut self, topic: &str) {
        self.topics.remove(topic);
    }

    /// Whether the client subscribes to `topic`.
    pub fn is_subscribed(&self, topic: &str) -> bool {
        self.topics.contains_key(topic)
    }

    /// Queues a message of `topic` if subscribed; returns whether it was queued.
    pub fn push_topic(&mut self, topic: &str, text: Arc<str>) -> bool {
        let Some(q) = self.topics.get_mut(topic) else {
            return false;
        };
        if q.msgs.len() >= q.cap {
            q.msgs.pop_front();
            self.dropped += 1;
        }
        q.msgs.push_back((self.next_seq, text));
        self.next_seq += 1;
        true
    }

    /// Number of queued messages (all queues).
    pub fn len(&self) -> usize {
        self.control.len() + self.topics.values().map(|q| q.msgs.len()).sum::<usize>()
    }

    /// Whether nothing is queued.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The next message due at `now`: control first, then the oldest message among the topics
    /// whose throttle interval has passed; marks it sent.
    pub fn pop_ready(&mut self, now: Instant) -> Next {
        if let Some(c) = self.control.pop_front() {
            return Next::Send(c);
        }
        let mut best: Option<(&String, u64)> = None;
        let mut wait: Option<Instant> = None;
        for (topic, q) in &self.topics {
            let Some(&(seq, _)) = q.msgs.front() else {
                continue;
            };
            match q.due() {
                Some(due) if due > now => wait = Some(wait.map_or(due, |w| w.min(due))),
                _ => {
                    if best.is_none_or(|(_, s)| seq < s) {
                        best = Some((topic, seq));
                    }
                }
            }
        }
        if let Some((topic, _)) = best {
            let topic = topic.clone();
            if let Some(q) = self.topics.get_mut(&topic) {
                if let Some((_, text)) = q.msgs.pop_front() {
                    q.last_sent = Some(now);
                    return Next::Send(text);
                }
            }
        }
        wait.map_or(Next::Idle, Next::WaitUntil)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(x: &str) -> Arc<str> {
        Arc::from(x)
    }

    fn sent(n: Next) -> String {
        match n {
            Next::Send(t) => t.to_string(),
            other => panic!("expected a message, got {other:?}"),
        }
    }

    #[test]
    fn unsubscribed_topics_are_not_queued() {
        let mut o = Outbox::new(4, 4);
        assert!(!o.push_topic("/a", s("1")));
        assert_eq!(o.pop_ready(Instant::now()), Next::Idle);
    }

    #[test]
    fn queue_length_keeps_newest() {
        let mut o = Outbox::new(4, 4);
        o.subscribe("/a", 0, 3);
        for i in 0..10 {
            o.push_topic("/a", s(&i.to_string()));
        }
        assert_eq!(o.dropped, 7);
        let now = Instant::now();
        let got: Vec<_> = (0..3).map(|_| sent(o.pop_ready(now))).collect();
        assert_eq!(got, ["7", "8", "9"]);
        assert_eq!(o.pop_ready(now), Next::Idle);
    }

    #[test]
    fn default_queue_for_zero_length() {
        let mut o = Outbox::new(2, 4);
        o.subscribe("/a", 0, 0);
        for i in 0..5 {
            o.push_topic("/a", s(&i.to_string()));
        }
        assert_eq!(o.len(), 2);
    }

    #[test]
    fn throttle_spaces_messages() {
        let mut o = Outbox::new(4, 4);
        o.subscribe("/a", 100, 1);
        let t0 = Instant::now();
        o.push_topic("/a", s("1"));
        assert_eq!(sent(o.pop_ready(t0)), "1");
        o.push_topic("/a", s("2"));
        o.push_topic("/a", s("3"));
        let t50 = t0 + Duration::from_millis(50);
        assert_eq!(
            o.pop_ready(t50),
            Next::WaitUntil(t0 + Duration::from_millis(100))
        );
        assert_eq!(sent(o.pop_ready(t0 + Duration::from_millis(100))), "3");
    }

    #[test]
    fn control_first_and_fair_across_topics() {
        let mut o = Outbox::new(4, 2);
        o.subscribe("/a", 0, 4);
        o.subscribe("/b", 0, 4);
        o.push_topic("/b", s("b1"));
        o.push_topic("/a", s("a1"));
        o.push_control(s("c1"));
        o.push_control(s("c2"));
        o.push_control(s("c3"));
        let now = Instant::now();
        let got: Vec<_> = (0..4).map(|_| sent(o.pop_ready(now))).collect();
        assert_eq!(got, ["c2", "c3", "b1", "a1"]);
    }
}

//! The wire contract at connection time and per block, over real iceoryx2 shared memory (one
//! process, two nodes): a peer built for another grid is refused when it opens a topic, with a
//! message that names both sides; a block with an unexpected tick is a protocol error; a block
//! sent after the barrier arrives intact, to a napping subscriber (without a listener) too.
use rodloop_shared::blocks::{Header, Layout, Measurement, Truth};
use rodloop_shared::transport::{node, Domain, Observed, Ports, Topic, TopicName, TransportError};
use std::time::Duration;

/// A fresh domain of this test's own, removed when dropped.
struct Scratch(Domain);

impl Drop for Scratch {
    fn drop(&mut self) {
        self.0.remove();
    }
}

fn domain(tag: &str) -> Scratch {
    Scratch(Domain::private(&format!("rlt{tag}")).expect("a private domain"))
}

const ONE: Ports = Ports {
    subscribers: 1,
    listeners: 1,
};

#[test]
fn a_peer_for_another_grid_is_refused_naming_both() {
    let d = domain("m");
    let p = &d.0;
    let a = node(p, "a").expect("node");
    let grid = |n: usize| Layout::grid(n, 0.5 / (n as f64 - 1.0));
    let _ours = Topic::<Measurement>::create(&a, p, TopicName::Measurement, grid(21), ONE)
        .expect("created");
    let b = node(p, "b").expect("node");
    let err = Topic::<Measurement>::open(&b, p, TopicName::Measurement, grid(41))
        .err()
        .expect("41 nodes against 21 is refused");
    let text = err.to_string();
    assert!(matches!(err, TransportError::Mismatch { .. }), "{text}");
    assert!(
        text.contains("21 nodes") && text.contains("41 nodes"),
        "{text}"
    );
    drop((a, b));
}

#[test]
fn blocks_arrive_intact_and_an_unexpected_tick_is_a_protocol_error() {
    let d = domain("t");
    let p = &d.0;
    let a = node(p, "a").expect("node");
    let b = node(p, "b").expect("node");
    let layout = Header::new(0, 2e-4, 5).layout();
    let pub_topic =
        Topic::<Measurement>::create(&a, p, TopicName::Measurement, layout, ONE).expect("create");
    let sub_topic =
        Topic::<Measurement>::open(&b, p, TopicName::Measurement, layout).expect("open");
    let receiver = sub_topic.subscriber().expect("subscriber");
    let never = || None;
    let sender = pub_topic
        .publisher_for(1, 1, Duration::from_secs(5), &never)
        .expect("the subscriber is there");
    sender
        .send(|m| {
            m.header = Header::new(0, 2e-4, 5);
            m.y[2][4] = 0.125;
        })
        .expect("sent");
    let got = receiver
        .next(0, Duration::from_secs(5), &never)
        .expect("tick 0 arrives");
    assert_eq!(got.y[2][4], 0.125);
    assert_eq!(got.header.nodes, 5);
    drop(got);
    sender
        .send(|m| m.header = Header::new(7, 2e-4, 5))
        .expect("sent");
    let err = receiver
        .next(1, Duration::from_secs(5), &never)
        .expect_err("tick 7 where 1 was due");
    assert!(
        err.to_string().contains("tick 7") && err.to_string().contains("protocol error"),
        "{err}"
    );
    // silence is reported as such, naming who is silent
    let err = receiver
        .next(2, Duration::from_millis(50), &never)
        .expect_err("nothing comes");
    assert!(err.to_string().contains("the driver"), "{err}");
    drop(receiver);
    drop(sender);
    drop((pub_topic, sub_topic, a, b));
}

/// A napping subscriber (the recorder's) has no listener: the start-up barrier counts it among
/// the subscribers and not among the listeners, it still gets every block in order without
/// being woken, and a barrier that waits for one listener more than there are gives up naming
/// both counts.
#[test]
fn a_napping_subscriber_is_a_subscriber_without_a_listener_and_gets_every_block() {
    let d = domain("n");
    let p = &d.0;
    let a = node(p, "a").expect("node");
    let b = node(p, "b").expect("node");
    let layout = Header::new(0, 2e-4, 5).layout();
    let two = Ports {
        subscribers: 2,
        listeners: 2,
    };
    let pub_topic =
        Topic::<Measurement>::create(&a, p, TopicName::Measurement, layout, two).expect("create");
    let sub_topic =
        Topic::<Measurement>::open(&b, p, TopicName::Measurement, layout).expect("open");
    let woken = sub_topic.subscriber().expect("subscriber");
    let napping = sub_topic
        .napping_subscriber(Duration::from_micros(200))
        .expect("subscriber");
    let never = || None;
    let err = pub_topic
        .publisher_for(2, 2, Duration::from_millis(100), &never)
        .err()
        .expect("only one of the two subscribers listens");
    assert!(
        err.to_string()
            .contains("2 of 2 subscribers (1 of 2 listening)"),
        "{err}"
    );
    let sender = pub_topic
        .publisher_for(2, 1, Duration::from_secs(5), &never)
        .expect("two subscribers, one listening");
    for k in 0..50u64 {
        sender
            .send(|m| {
                m.header = Header::new(k, 2e-4, 5);
                m.y[0][3] = k as f64;
            })
            .expect("sent");
        let got = woken
            .next(k, Duration::from_secs(5), &never)
            .expect("woken");
        assert_eq!(got.y[0][3], k as f64);
    }
    for k in 0..50u64 {
        let got = napping
            .next(k, Duration::from_secs(5), &never)
            .expect("every block, in order");
        assert_eq!(got.y[0][3], k as f64);
    }
    drop((woken, napping, sender));
    drop((pub_topic, sub_topic, a, b));
}

/// The launcher's services admit only the run's peers: a service that exists before the run is
/// refused, a peer without the run's secret cannot open one, a subscriber beyond the loop's is
/// refused, a second publisher too, and a block of any publisher but the one named at the
/// start is a protocol error of that topic.
#[test]
fn a_runs_services_admit_only_its_peers() {
    let d = domain("s");
    let p = &d.0;
    let a = node(p, "launcher").expect("node");
    let layout = Header::new(0, 2e-4, 5).layout();
    let topic =
        Topic::<Measurement>::create(&a, p, TopicName::Measurement, layout, ONE).expect("create");
    // made again (a squatter's service found by the launcher): refused
    let again = Topic::<Measurement>::create(&a, p, TopicName::Measurement, layout, ONE)
        .err()
        .expect("exists");
    assert!(
        again.to_string().contains("exists before the run"),
        "{again}"
    );
    // a peer of another run (another secret) is refused
    let stranger = Domain::with_secret(&p.prefix, &p.root, "not-the-secret");
    let b = node(&stranger, "stranger").expect("node");
    let refused = Topic::<Measurement>::open(&b, &stranger, TopicName::Measurement, layout)
        .err()
        .expect("no secret");
    assert!(refused.to_string().contains("not this run's"), "{refused}");
    // another block type on the topic: both sizes named
    let c = node(p, "other").expect("node");
    let typed = Topic::<Truth>::open(&c, p, TopicName::Measurement, layout)
        .err()
        .expect("another type");
    let text = typed.to_string();
    assert!(
        text.contains(&size_of::<Measurement>().to_string())
            && text.contains(&size_of::<Truth>().to_string()),
        "{text}"
    );
    // the one subscriber and the one publisher the loop has: nobody else gets one
    let peer = Topic::<Measurement>::open(&c, p, TopicName::Measurement, layout).expect("open");
    let receiver = peer.subscriber().expect("the loop's subscriber");
    assert!(peer.subscriber().is_err(), "a second subscriber");
    let never = || None;
    let sender = topic
        .publisher_for(1, 1, Duration::from_secs(5), &never)
        .expect("publisher");
    let second = peer
        .publisher_for(1, 1, Duration::from_secs(5), &never)
        .err()
        .expect("a second publisher");
    assert!(
        second.to_string().contains("another process publishes"),
        "{second}"
    );
    // the receiver takes blocks of the named publisher only
    receiver.from_publisher(Some(topic.publisher_id().expect("one publisher") ^ 1));
    sender
        .send(|m| m.header = Header::new(0, 2e-4, 5))
        .expect("sent");
    let err = receiver
        .next(0, Duration::from_secs(5), &never)
        .expect_err("not the named publisher");
    assert!(
        matches!(
            err,
            TransportError::BadBlock {
                topic: TopicName::Measurement,
                ..
            }
        ),
        "{err}"
    );
    receiver.from_publisher(topic.publisher_id());
    sender
        .send(|m| m.header = Header::new(1, 2e-4, 5))
        .expect("sent");
    receiver
        .next(1, Duration::from_secs(5), &never)
        .expect("the named publisher's block");
    drop((receiver, sender, peer, topic, a, b, c));
}

/// An observer that never reads holds nobody up: the observer service's publisher offers
/// many times its buffer and never waits; the observer then finds the newest blocks.
#[test]
fn an_observer_that_never_reads_holds_nobody_up() {
    let d = domain("o");
    let p = &d.0;
    let a = node(p, "launcher").expect("node");
    let layout = Header::new(0, 2e-4, 5).layout();
    let observed =
        Observed::<Measurement>::create(&a, TopicName::Measurement, layout).expect("create");
    let b = node(p, "monitor").expect("node");
    let service = b
        .service_builder(
            &Observed::<Measurement>::service_name(TopicName::Measurement)
                .as_str()
                .try_into()
                .expect("a name"),
        )
        .publish_subscribe::<Measurement>()
        .open()
        .expect("open");
    let subscriber = service.subscriber_builder().create().expect("subscriber");
    let started = std::time::Instant::now();
    let mut m = rodloop_shared::blocks::boxed::<Measurement>();
    for k in 0..4096u64 {
        m.header = Header::new(k, 2e-4, 5);
        observed.offer(&m);
    }
    assert!(
        started.elapsed() < Duration::from_secs(10),
        "the offers waited for the observer"
    );
    let first = subscriber
        .receive()
        .expect("receive")
        .expect("a block is there");
    assert!(
        first.header.tick > 0,
        "the oldest blocks were dropped for it"
    );
    drop((first, subscriber, service, observed, a, b));
}

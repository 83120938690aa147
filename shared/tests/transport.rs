//! The wire contract at connection time and per block, over real iceoryx2 shared memory (one
//! process, two nodes): a peer built for another grid is refused when it opens a topic, with a
//! message that names both sides; a block with an unexpected tick is a protocol error; a block
//! sent after the barrier arrives intact, to a napping subscriber (without a listener) too.
use rodloop_shared::blocks::{Header, Layout, Measurement};
use rodloop_shared::transport::{node, remove_leftovers, Topic, TopicName, TransportError};
use std::time::Duration;

fn prefix(tag: &str) -> String {
    format!("rlt{}{tag}_", std::process::id())
}

#[test]
fn a_peer_for_another_grid_is_refused_naming_both() {
    let p = prefix("m");
    let a = node(&p, "a").expect("node");
    let grid = |n: usize| Layout::grid(n, 0.5 / (n as f64 - 1.0));
    let _ours = Topic::<Measurement>::open(&a, TopicName::Measurement, grid(21)).expect("created");
    let b = node(&p, "b").expect("node");
    let err = Topic::<Measurement>::open(&b, TopicName::Measurement, grid(41))
        .err()
        .expect("41 nodes against 21 is refused");
    let text = err.to_string();
    assert!(matches!(err, TransportError::Mismatch { .. }), "{text}");
    assert!(
        text.contains("21 nodes") && text.contains("41 nodes"),
        "{text}"
    );
    drop((a, b));
    remove_leftovers(&p);
}

#[test]
fn blocks_arrive_intact_and_an_unexpected_tick_is_a_protocol_error() {
    let p = prefix("t");
    let a = node(&p, "a").expect("node");
    let b = node(&p, "b").expect("node");
    let pub_topic =
        Topic::<Measurement>::open(&a, TopicName::Measurement, Header::new(0, 2e-4, 5).layout())
            .expect("open");
    let sub_topic =
        Topic::<Measurement>::open(&b, TopicName::Measurement, Header::new(0, 2e-4, 5).layout())
            .expect("open");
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
    remove_leftovers(&p);
}

/// A napping subscriber (the recorder's) has no listener: the start-up barrier counts it among
/// the subscribers and not among the listeners, it still gets every block in order without
/// being woken, and a barrier that waits for one listener more than there are gives up naming
/// both counts.
#[test]
fn a_napping_subscriber_is_a_subscriber_without_a_listener_and_gets_every_block() {
    let p = prefix("n");
    let a = node(&p, "a").expect("node");
    let b = node(&p, "b").expect("node");
    let layout = Header::new(0, 2e-4, 5).layout();
    let pub_topic = Topic::<Measurement>::open(&a, TopicName::Measurement, layout).expect("open");
    let sub_topic = Topic::<Measurement>::open(&b, TopicName::Measurement, layout).expect("open");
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
    remove_leftovers(&p);
}

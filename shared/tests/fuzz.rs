//! Fuzzing, for a bounded number of cases, the two places where bytes from outside enter a run:
//! the configuration (a TOML file and `--set KEY=VALUE`) and the block decoder (a record's
//! messages). Neither may panic, whatever it is given; what they accept must mean what it says:
//! an accepted configuration writes out and reads back equal, and a decoded block encodes back
//! to exactly the bytes it came from. The cases are drawn from a fixed seed: a failure repeats.
use proptest::prelude::*;
use rodloop_shared::blocks::{
    boxed, Block, Command, Estimate, Layout, Measurement, Truth, VERSION,
};
use rodloop_shared::config::Config;

/// A value as `--set` would get it: numbers of every kind (NaN, infinities, huge, negative),
/// booleans, strings, arrays, tables, and text that is no TOML at all.
fn value() -> impl Strategy<Value = String> {
    prop_oneof![
        any::<i64>().prop_map(|v| v.to_string()),
        any::<f64>().prop_map(|v| format!("{v:?}")),
        (-1e3f64..1e3).prop_map(|v| v.to_string()),
        (0u64..200).prop_map(|v| v.to_string()),
        Just("nan".to_string()),
        Just("-inf".to_string()),
        any::<bool>().prop_map(|v| v.to_string()),
        "[a-z_ ]{0,12}".prop_map(|s| format!("\"{s}\"")),
        "[a-z0-9_.\\[\\]{}=, -]{0,16}",
        prop::collection::vec(-10.0f64..10.0, 0..5).prop_map(|v| format!("{v:?}")),
        Just("{ a = 1 }".to_string()),
    ]
}

/// A key: one of the configuration's own (most of the time), or one it does not have.
fn key() -> impl Strategy<Value = String> {
    let keys = Config::keys();
    prop_oneof![
        4 => prop::sample::select(keys),
        1 => "[a-z]{1,8}(\\.[a-z_]{1,10}){0,2}",
    ]
}

/// Writes `text` to a fresh file and loads it as a configuration file.
fn load_file(text: &str, case: u64) -> Result<Config, rodloop_shared::config::ConfigError> {
    let path =
        std::env::temp_dir().join(format!("rodloop-fuzz-{}-{case}.toml", std::process::id()));
    std::fs::write(&path, text).expect("temp file");
    let r = Config::load(Some(&path), &[]);
    let _ = std::fs::remove_file(&path);
    r
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, failure_persistence: None, rng_seed: proptest::test_runner::RngSeed::Fixed(6), ..ProptestConfig::default() })]

    #[test]
    fn any_set_is_accepted_or_named_never_a_panic(pairs in prop::collection::vec((key(), value()), 0..6)) {
        let sets: Vec<String> = pairs.iter().map(|(k, v)| format!("{k}={v}")).collect();
        match Config::load(None, &sets) {
            // what is accepted reads back equal from the file it writes
            Ok(config) => {
                let text = toml::to_string(&config).expect("a config serializes");
                let again = load_file(&text, sets.len() as u64).expect("reads back");
                prop_assert_eq!(again, config);
            }
            Err(e) => prop_assert!(!e.key.is_empty() && !e.message.is_empty(), "{e}"),
        }
    }

    #[test]
    fn any_file_is_accepted_or_named_never_a_panic(
        lines in prop::collection::vec((key(), value()), 0..6),
        junk in "[\\[\\]a-z0-9=\"#. \n-]{0,60}",
        case in any::<u64>(),
    ) {
        // a file of `key = value` lines under their tables, with junk at the end
        let mut text = String::new();
        for (k, v) in &lines {
            match k.rsplit_once('.') {
                Some((table, leaf)) => text.push_str(&format!("[{table}]\n{leaf} = {v}\n")),
                None => text.push_str(&format!("{k} = {v}\n")),
            }
        }
        text.push_str(&junk);
        if let Err(e) = load_file(&text, case) {
            prop_assert!(!e.message.is_empty(), "{e}");
        }
    }
}

/// Decodes `bytes` as a `B`; what decodes must encode back to the same bytes, and the checks
/// a receiver makes of it (grid, tick, finiteness) answer without a panic.
fn decode_round_trip<B: Block>(bytes: &[u8]) -> Result<(), TestCaseError> {
    let mut b = boxed::<B>();
    if b.decode(bytes).is_ok() {
        let mut again = Vec::new();
        b.encode(&mut again);
        prop_assert_eq!(&again[..], bytes);
        let _ = b.check_finite();
        let _ = Layout::grid(21, 0.025).check(b.header(), "fuzz", 0);
    }
    Ok(())
}

/// A valid encoding of an `n`-node block of `columns` columns, then bytes flipped, cut or added.
fn block_bytes(columns: usize) -> impl Strategy<Value = Vec<u8>> {
    (0usize..170, any::<u64>(), any::<u64>()).prop_flat_map(move |(n, tick, layout)| {
        let mut head = Vec::new();
        head.extend_from_slice(&tick.to_le_bytes());
        head.extend_from_slice(&tick.to_le_bytes());
        head.extend_from_slice(&(tick as f64 * 2e-4).to_le_bytes());
        head.extend_from_slice(&(n as u32).to_le_bytes());
        head.extend_from_slice(&VERSION.to_le_bytes());
        head.extend_from_slice(&layout.to_le_bytes());
        head.extend_from_slice(&0.025f64.to_le_bytes());
        let body = prop::collection::vec(any::<u8>(), 8 * n * columns..=8 * n * columns);
        let edits = prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..4);
        (
            Just(head),
            body,
            edits,
            0usize..3,
            any::<prop::sample::Index>(),
        )
            .prop_map(|(head, body, edits, cut, at)| {
                let mut bytes = head;
                bytes.extend(body);
                for (i, v) in edits {
                    let i = i.index(bytes.len());
                    bytes[i] = v;
                }
                match cut {
                    0 => {}
                    1 => bytes.truncate(at.index(bytes.len() + 1)),
                    _ => bytes.push(0),
                }
                bytes
            })
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 3000, failure_persistence: None, rng_seed: proptest::test_runner::RngSeed::Fixed(6), ..ProptestConfig::default() })]

    #[test]
    fn any_bytes_decode_or_are_refused_never_a_panic(bytes in prop::collection::vec(any::<u8>(), 0..600)) {
        decode_round_trip::<Measurement>(&bytes)?;
        decode_round_trip::<Truth>(&bytes)?;
        decode_round_trip::<Estimate>(&bytes)?;
        decode_round_trip::<Command>(&bytes)?;
    }

    #[test]
    fn damaged_blocks_decode_exactly_or_are_refused(
        m in block_bytes(Measurement::COLUMNS),
        t in block_bytes(Truth::COLUMNS),
        e in block_bytes(Estimate::COLUMNS),
        c in block_bytes(Command::COLUMNS),
    ) {
        decode_round_trip::<Measurement>(&m)?;
        decode_round_trip::<Truth>(&t)?;
        decode_round_trip::<Estimate>(&e)?;
        decode_round_trip::<Command>(&c)?;
    }
}

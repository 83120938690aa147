"""Recomputes a rodloop run's digests from its run.mcap with the PyPI mcap reader and the PyPI
xxhash package, knowing nothing of rodloop's code: a topic's digest is XXH3-128 of its blocks'
bytes (the record's messages on /rodloop/<topic>) laid end to end in the order they were
written, the run's digest XXH3-128 of the four topics' digests (16 bytes each, most significant
first) in the order measurement, truth, estimate, command. Prints them as one JSON document
for the Rust test to hold to summary.json (tests/e2e/view.rs). Usage: check_digests.py RUN.MCAP"""

import json
import sys

import xxhash
from mcap.reader import make_reader

TOPICS = ["measurement", "truth", "estimate", "command"]


def main(path):
    hashers = {t: xxhash.xxh3_128() for t in TOPICS}
    blocks = {t: 0 for t in TOPICS}
    last = {t: -1 for t in TOPICS}
    with open(path, "rb") as f:
        reader = make_reader(f)
        names = ["/rodloop/" + t for t in TOPICS]
        # the order the messages were written in, which is the run's tick order
        for _, channel, message in reader.iter_messages(topics=names, log_time_order=False):
            topic = channel.topic.removeprefix("/rodloop/")
            if message.log_time < last[topic]:
                sys.exit(f"{channel.topic}: log time {message.log_time} after {last[topic]}")
            last[topic] = message.log_time
            hashers[topic].update(message.data)
            blocks[topic] += 1
    run = xxhash.xxh3_128()
    for t in TOPICS:
        run.update(hashers[t].digest())
    out = {
        "digest": run.hexdigest(),
        "digests": {t: {"digest": hashers[t].hexdigest(), "blocks": blocks[t]} for t in TOPICS},
    }
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])

// The Foxglove WebSocket protocol's own client, timing one channel: connect to a server,
// subscribe to TOPIC, and from its first message on, note each message's log time (the
// server's stamp, ns) for SECONDS of log time; then print one JSON line {topic, log_ns: [...]}
// (strings: the ns exceed a double).
// Stops at the deadline TIMEOUT_S whatever it has.
// Usage: node ws_rate.mjs ws://127.0.0.1:8765 TOPIC SECONDS TIMEOUT_S
import { connectAgainUntil } from "./connect.mjs";

const [url, topic, secondsText, timeoutText] = process.argv.slice(2);
const span = BigInt(Math.round(Number(secondsText) * 1e9));
const deadline = setTimeout(finish, Number(timeoutText) * 1000);
const logNs = [];
let subscription = null;
let done = false;
let current = null;

function setUp(client) {
  subscription = null;
  client.on("advertise", (advertised) => {
    const channel = advertised.find((c) => c.topic === topic);
    if (channel && subscription === null) subscription = client.subscribe(channel.id);
  });
  client.on("message", ({ subscriptionId, timestamp }) => {
    if (subscriptionId !== subscription) return;
    if (logNs.length && timestamp - logNs[0] > span) return finish();
    logNs.push(timestamp);
  });
  current = client;
}

function finish() {
  if (done) return;
  done = true;
  clearTimeout(deadline);
  const row = { topic, log_ns: logNs.map(String) };
  process.stdout.write(JSON.stringify(row) + "\n");
  current?.close();
  process.exit(0);
}
connectAgainUntil(url, () => done, setUp);

// The Foxglove WebSocket protocol's own client: connect to a server, subscribe to every channel
// it advertises, decode each channel's first messages by its schema and print one JSON line per
// channel ({topic, schemaName, schemaEncoding, encoding, messages, first}). Stops when every
// topic named on the command line has a message, or at the deadline.
// Usage: node ws_client.mjs ws://127.0.0.1:8765 TIMEOUT_S TOPIC...
import { connectAgainUntil } from "./connect.mjs";
import { decoderFor, summary } from "./decode.mjs";

const [url, timeoutText, ...wanted] = process.argv.slice(2);
const deadline = setTimeout(finish, Number(timeoutText) * 1000);
const channels = new Map(); // subscription id -> channel state
const byTopic = new Map();

function setUp(client) {
  client.on("advertise", (advertised) => {
    for (const channel of advertised) {
      if (byTopic.has(channel.topic)) continue;
      const bytes = channel.schemaEncoding === "protobuf"
        ? Buffer.from(channel.schema, "base64") : Buffer.from(channel.schema, "utf8");
      const state = {
        topic: channel.topic, schemaName: channel.schemaName,
        schemaEncoding: channel.schemaEncoding, encoding: channel.encoding,
        decode: decoderFor(channel.schemaName, channel.schemaEncoding, bytes),
        messages: 0, first: null, error: null,
      };
      byTopic.set(channel.topic, state);
      channels.set(client.subscribe(channel.id), state);
    }
  });
  client.on("message", ({ subscriptionId, data }) => {
    const state = channels.get(subscriptionId);
    if (!state) return;
    state.messages += 1;
    if (state.first === null) {
      try {
        state.first = summary(state.decode(new Uint8Array(data.buffer, data.byteOffset, data.byteLength)));
      } catch (error) {
        state.error = String(error);
      }
    }
    if (wanted.every((topic) => byTopic.get(topic)?.first)) finish();
  });
  current = client;
}

let done = false;
let current = null;
function finish() {
  if (done) return;
  done = true;
  clearTimeout(deadline);
  for (const state of byTopic.values()) {
    const { decode, ...shown } = state;
    process.stdout.write(JSON.stringify(shown) + "\n");
  }
  current?.close();
  process.exit(0);
}
connectAgainUntil(url, () => done, setUp);

// The MCAP project's reader (@mcap/core over @mcap/nodejs): list a recording's channels with
// their schemas and message counts, decoding each channel's first message by its schema; one
// JSON line per channel. Usage: node mcap_read.mjs FILE.mcap
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { decompress } from "fzstd";
import { decoderFor, summary } from "./decode.mjs";

const handle = await open(process.argv[2], "r");
const reader = await McapIndexedReader.Initialize({
  readable: new FileHandleReadable(handle),
  decompressHandlers: { zstd: (data, size) => decompress(data, new Uint8Array(Number(size))) },
});
const states = new Map();
for (const [id, channel] of reader.channelsById) {
  const schema = reader.schemasById.get(channel.schemaId);
  states.set(id, {
    topic: channel.topic,
    schemaName: schema?.name ?? "",
    schemaEncoding: schema?.encoding ?? "",
    encoding: channel.messageEncoding,
    decode: schema ? decoderFor(schema.name, schema.encoding, schema.data) : null,
    messages: 0, first: null, error: null,
  });
}
for await (const message of reader.readMessages()) {
  const state = states.get(message.channelId);
  state.messages += 1;
  if (state.first === null && state.decode) {
    try { state.first = summary(state.decode(message.data)); } catch (error) { state.error = String(error); }
  }
}
for (const state of states.values()) {
  const { decode, ...shown } = state;
  process.stdout.write(JSON.stringify(shown) + "\n");
}
await handle.close();

// Decoding a channel's messages by its schema, as a Foxglove client does: protobuf through the
// FileDescriptorSet the channel carries, JSON as JSON. No bellabot code.
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";

export function decoderFor(schemaName, schemaEncoding, schemaBytes) {
  if (schemaEncoding === "protobuf") {
    const set = descriptor.FileDescriptorSet.decode(schemaBytes);
    const root = protobuf.Root.fromDescriptor(set);
    const type = root.lookupType(schemaName);
    return (bytes) => type.toObject(type.decode(bytes), { longs: Number, bytes: Array });
  }
  if (schemaEncoding === "jsonschema" || schemaEncoding === "" || schemaEncoding === undefined) {
    const text = new TextDecoder();
    return (bytes) => JSON.parse(text.decode(bytes));
  }
  throw new Error(`no decoder for schema encoding ${schemaEncoding}`);
}

// A short account of a decoded message, enough for a test to check what it carried.
export function summary(message) {
  const out = {};
  for (const [key, value] of Object.entries(message)) {
    if (Array.isArray(value)) out[key] = { length: value.length, first: value.length ? summary1(value[0]) : null };
    else out[key] = summary1(value);
  }
  return out;
}

function summary1(value) {
  if (Array.isArray(value)) return { length: value.length };
  if (value !== null && typeof value === "object") return summary(value);
  return value;
}

// A client of the Foxglove WebSocket protocol's own package that connects again whenever the
// server closes it, until `ended()`: `setUp(client)` registers its handlers on each connection.
import wsProtocol from "@foxglove/ws-protocol";
import WebSocket from "ws";
const { FoxgloveClient } = wsProtocol;

export function connectAgainUntil(url, ended, setUp) {
  const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL, "foxglove.sdk.v1"]);
  const client = new FoxgloveClient({ ws });
  client.on("error", () => {});
  client.on("close", () => {
    if (!ended()) setTimeout(() => connectAgainUntil(url, ended, setUp), 200);
  });
  setUp(client);
}

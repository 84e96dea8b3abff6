// Publish one goal on /fleet/goal with Foxglove's own client library (@foxglove/ws-protocol),
// then call the server's estop service (a barrier: the server handles one client's messages in
// order, so the goal was handled before the call is answered).
//
//   node tests/js/foxglove_goal.js ws://127.0.0.1:PORT '{"x": 5, "y": -2, "theta_deg": 0}' [estop]
//
// Prints one JSON line per event on stdout: {"serverInfo": {...}}, {"published": id},
// {"estop": response} or {"error": ...}. With "estop" it exits 0 once the estop call is
// answered; without, once the goal is written. 1 on error.
"use strict";
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");

const [url, goal, barrier] = process.argv.slice(2);
const SUBPROTOCOL = "foxglove.sdk.v1"; // foxglove-sdk refuses the older foxglove.websocket.v1
const GOAL_SCHEMA = JSON.stringify({ title: "fleetd.Goal", type: "object" });
const say = (obj) => process.stdout.write(JSON.stringify(obj) + "\n");
const fail = (err) => { say({ error: String(err) }); process.exit(1); };
setTimeout(() => fail("timed out"), 30000).unref();

const client = new FoxgloveClient({ ws: new WebSocket(url, [SUBPROTOCOL]) });
let info = null;
let services = null;
let sent = false;

function go() {
  if (sent || !info || !services) return;
  sent = true;
  const caps = info.capabilities || [];
  let channel = null;
  if (caps.includes("clientPublish")) {
    channel = client.advertise({ topic: "/fleet/goal", encoding: "json", schemaName: "fleetd.Goal",
                                 schemaEncoding: "jsonschema", schema: GOAL_SCHEMA });
  } else {
    // no client publish offered: send anyway (channel 1), as a careless client would
    channel = 1;
    client.advertise({ topic: "/fleet/goal", encoding: "json", schemaName: "fleetd.Goal" });
  }
  client.sendMessage(channel, new TextEncoder().encode(goal));
  say({ published: channel });
  if (barrier !== "estop") {
    client.close(); // the close frame follows the message: it was written
    return;
  }
  const estop = services.get("estop");
  if (!estop) fail("no estop service");
  client.sendServiceCallRequest({ serviceId: estop.id, callId: 7, encoding: "json",
                                  data: new DataView(new TextEncoder().encode("{}").buffer) });
}

client.on("error", fail);
client.on("serverInfo", (msg) => { info = msg; say({ serverInfo: msg }); go(); });
client.on("close", () => { if (barrier !== "estop") process.exit(0); });
client.on("advertiseServices", (list) => {
  services = services || new Map();
  for (const s of list) services.set(s.name, s);
  go();
});
client.on("serviceCallResponse", (res) => {
  say({ estop: JSON.parse(new TextDecoder().decode(res.data)) });
  client.close();
  process.exit(0);
});
client.on("serviceCallFailure", (res) => fail(`service call failed: ${res.message}`));

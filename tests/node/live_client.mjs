// A Foxglove WebSocket protocol client (@foxglove/ws-protocol over ws) for `bipform run --live`:
// subscribes to every channel the server advertises, validates each scene against
// @foxglove/schemas, and records the step k of every message per topic. It prints
// {"subscribed": n} once it has subscribed, then, when the run's final status has arrived and
// the final scene has been sent again (the server keeps serving the last state), a JSON summary.
// usage: node live_client.mjs ws://HOST:PORT TIMEOUT_S
import { createRequire } from "node:module";
import wsProtocol from "@foxglove/ws-protocol";
import Ajv2020 from "ajv/dist/2020.js";
import WebSocket from "ws";

const require = createRequire(import.meta.url);
const { FoxgloveClient } = wsProtocol;
// the Foxglove SDK (foxglove-sdk 0.30) names the protocol foxglove.sdk.v1; its messages are
// those of ws-protocol's spec (foxglove.websocket.v1), which this client speaks
const SDK_SUBPROTOCOL = "foxglove.sdk.v1";
const foxglove = require("@foxglove/schemas/jsonschema");
const [url, timeoutText] = process.argv.slice(2);
const ajv = new Ajv2020({ strict: false, allErrors: true });
const validateScene = ajv.compile(foxglove.SceneUpdate);
const validateLog = ajv.compile(foxglove.Log);

const client = new FoxgloveClient({ ws: new WebSocket(url, [SDK_SUBPROTOCOL, FoxgloveClient.SUPPORTED_SUBPROTOCOL]) });
const bySub = new Map(); // subscription id -> channel
const steps = {}; // topic -> [k, ...] in arrival order
const problems = [];
const schemas = {};
let final = null; // the terminal status message
let sceneAfterFinal = 0;
let lastSceneK = -1;
const decoder = new TextDecoder();

let finished = false;
function done(code) {
  if (finished) return;
  finished = true;
  console.log(JSON.stringify({ steps, schemas, final, sceneAfterFinal, problems }));
  client.close();
  process.exit(code);
}
setTimeout(() => {
  problems.push(`timeout after ${timeoutText} s`);
  done(1);
}, Number(timeoutText) * 1000);

client.on("error", (err) => problems.push(`client error: ${err?.message ?? err}`));
client.on("close", () => {
  problems.push("the server closed the connection");
  done(1);
});
client.on("advertise", (channels) => {
  for (const ch of channels) {
    schemas[ch.topic] = ch.schemaName;
    bySub.set(client.subscribe(ch.id), ch);
  }
  console.log(JSON.stringify({ subscribed: bySub.size }));
});
client.on("message", ({ subscriptionId, data }) => {
  const ch = bySub.get(subscriptionId);
  const obj = JSON.parse(decoder.decode(data));
  let k;
  if (ch.topic === "/formation/scene") {
    if (!validateScene(obj)) problems.push(`scene: ${ajv.errorsText(validateScene.errors)}`);
    const ts = obj.entities[0].timestamp;
    k = `${ts.sec}.${String(ts.nsec).padStart(9, "0")}`; // the step's time, as text
    if (final !== null) sceneAfterFinal += 1;
    lastSceneK = k;
  } else if (ch.topic === "/formation/events") {
    if (!validateLog(obj)) problems.push(`log: ${ajv.errorsText(validateLog.errors)}`);
    k = obj.message;
  } else {
    k = obj.k;
  }
  (steps[ch.topic] ??= []).push(k);
  if (ch.topic === "/formation/status" && ["ok", "error", "interrupted"].includes(obj.status)) {
    final ??= obj;
  }
  if (final !== null && sceneAfterFinal >= 2) done(problems.length ? 1 : 0);
});

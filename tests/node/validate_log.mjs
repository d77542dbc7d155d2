// Reads a bipform MCAP log with Foxglove's TypeScript reader (@mcap/core, indexed, zstd/lz4
// through @mcap/support) and validates every message against its schema: foxglove.* messages
// against the JSON Schemas @foxglove/schemas publishes (and the schema embedded in the log must
// be that one), bipform.* messages against the JSON Schema embedded in the log.
// usage: node validate_log.mjs LOG.mcap   -> prints a JSON summary; exit 1 on any problem.
import { open } from "node:fs/promises";
import { createRequire } from "node:module";
import { isDeepStrictEqual } from "node:util";
import { McapIndexedReader } from "@mcap/core";
import { loadDecompressHandlers } from "@mcap/support";
import Ajv2020 from "ajv/dist/2020.js";

const require = createRequire(import.meta.url);
const foxglove = require("@foxglove/schemas/jsonschema");

const path = process.argv[2];
if (!path) {
  console.error("usage: node validate_log.mjs LOG.mcap");
  process.exit(2);
}
const handle = await open(path, "r");
const size = (await handle.stat()).size;
const readable = {
  size: async () => BigInt(size),
  read: async (offset, length) => {
    const buf = new Uint8Array(Number(length));
    await handle.read(buf, 0, Number(length), Number(offset));
    return buf;
  },
};
const reader = await McapIndexedReader.Initialize({
  readable,
  decompressHandlers: await loadDecompressHandlers(),
});
const ajv = new Ajv2020({ strict: false, allErrors: true });
const validators = new Map(); // schema id -> validate function
const problems = [];
const topics = {};
for (const [id, schema] of reader.schemasById) {
  const text = new TextDecoder().decode(schema.data);
  let embedded;
  try {
    embedded = JSON.parse(text);
  } catch (err) {
    problems.push(`schema ${schema.name}: not JSON (${err.message})`);
    continue;
  }
  let ref = embedded;
  if (schema.name.startsWith("foxglove.")) {
    ref = foxglove[schema.name.slice("foxglove.".length)];
    if (ref === undefined) {
      problems.push(`schema ${schema.name}: not a Foxglove well-known schema`);
      continue;
    }
    if (!isDeepStrictEqual(embedded, ref)) {
      problems.push(`schema ${schema.name}: the log's JSON Schema differs from @foxglove/schemas'`);
    }
  }
  if (schema.encoding !== "jsonschema") problems.push(`schema ${schema.name}: encoding ${schema.encoding}`);
  validators.set(id, ajv.compile(ref));
}
for (const ch of reader.channelsById.values()) {
  const schema = reader.schemasById.get(ch.schemaId);
  topics[ch.topic] = { schema: schema?.name ?? "", encoding: ch.messageEncoding, count: 0, invalid: 0, sequences: [] };
}
let messages = 0;
const decoder = new TextDecoder();
for await (const msg of reader.readMessages()) {
  messages += 1;
  const ch = reader.channelsById.get(msg.channelId);
  const entry = topics[ch.topic];
  entry.count += 1;
  if (ch.topic.startsWith("/formation/")) entry.sequences.push(msg.sequence);
  const validate = validators.get(ch.schemaId);
  let obj;
  try {
    obj = JSON.parse(decoder.decode(msg.data));
  } catch (err) {
    entry.invalid += 1;
    problems.push(`${ch.topic} seq ${msg.sequence}: not JSON (${err.message})`);
    continue;
  }
  if (validate && !validate(obj)) {
    entry.invalid += 1;
    if (entry.invalid <= 3) {
      problems.push(`${ch.topic} seq ${msg.sequence}: ${ajv.errorsText(validate.errors)}`);
    }
  }
  if (ch.topic === "/formation/scene" && msg.sequence === 0) entry.first = obj;
}
await handle.close();
console.log(JSON.stringify({ path, library: reader.header.library, messages, topics, problems }));
process.exit(problems.length ? 1 : 0);

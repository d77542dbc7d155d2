// Writes the JSON Schemas of the Foxglove well-known types bipform logs use, exactly as
// @foxglove/schemas publishes them, to orchestrator/log/schemas/<name>.json (run: node export_schemas.mjs).
import { writeFileSync } from "node:fs";
import { createRequire } from "node:module";

const require = createRequire(import.meta.url);
const schemas = require("@foxglove/schemas/jsonschema");
const version = require("@foxglove/schemas/package.json").version;
const out = new URL("../../orchestrator/log/schemas/", import.meta.url);
for (const name of ["SceneUpdate", "Log"]) {
  writeFileSync(new URL(`foxglove.${name}.json`, out), JSON.stringify(schemas[name], null, 2) + "\n");
}
writeFileSync(new URL("VERSION", out), `@foxglove/schemas ${version}\n`);

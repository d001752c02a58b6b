// Reads an MCAP file with @mcap/core's indexed reader (the reader Foxglove uses), decodes
// every message (json, or msgpack) and validates it against its channel's JSON Schema with
// Ajv in strict mode (the draft the schema declares in $schema; formats checked). Prints one
// JSON object on stdout: channels (topic -> encoding, schema, count), metadata, the number
// of messages, how many log times differ from round(t * 1e9) where a message has t, and
// the first few problems. tests/test_export.py runs it: `node read_mcap.mjs FILE.mcap`.
import { open } from "node:fs/promises";

import { McapIndexedReader } from "@mcap/core";
import { loadDecompressHandlers } from "@mcap/support";
import { decode } from "@msgpack/msgpack";
import Ajv2020 from "ajv/dist/2020.js";
import addFormats from "ajv-formats";

const DRAFT = "https://json-schema.org/draft/2020-12/schema";

const file = await open(process.argv[2], "r");
const readable = {
  size: async () => BigInt((await file.stat()).size),
  read: async (offset, size) => {
    const buf = new Uint8Array(Number(size));
    const { bytesRead } = await file.read(buf, 0, Number(size), Number(offset));
    if (bytesRead !== Number(size)) throw new Error(`short read at ${offset}`);
    return buf;
  },
};
const reader = await McapIndexedReader.Initialize({
  readable, decompressHandlers: await loadDecompressHandlers(),
});

const ajv = new Ajv2020({ strict: true, allErrors: false });
addFormats(ajv);
const problems = [];
const validators = new Map();
for (const [id, schema] of reader.schemasById) {
  try {
    const s = JSON.parse(new TextDecoder().decode(schema.data));
    if (s.$schema !== DRAFT) problems.push(`schema ${schema.name}: $schema is ${s.$schema}`);
    validators.set(id, ajv.compile(s));
  } catch (e) {
    problems.push(`schema ${schema.name}: ${e.message}`);
  }
}

const channels = {};
for (const c of reader.channelsById.values()) {
  const s = reader.schemasById.get(c.schemaId);
  channels[c.topic] = { encoding: c.messageEncoding, schema: s?.name ?? "",
                        schema_encoding: s?.encoding ?? "", count: 0 };
}
const metadata = {};
for await (const m of reader.readMetadata()) metadata[m.name] = Object.fromEntries(m.metadata);

let messages = 0, timed = 0, offTime = 0, last = -1n, outOfOrder = 0;
const text = new TextDecoder("utf-8", { fatal: true });
for await (const m of reader.readMessages({ validateCrcs: true })) {
  const c = reader.channelsById.get(m.channelId);
  messages += 1;
  channels[c.topic].count += 1;
  if (m.logTime < last) outOfOrder += 1;
  last = m.logTime;
  let v;
  try {
    v = c.messageEncoding === "json" ? JSON.parse(text.decode(m.data)) : decode(m.data);
  } catch (e) {
    if (problems.length < 10) problems.push(`${c.topic} #${m.sequence}: ${e.message}`);
    continue;
  }
  const validate = validators.get(c.schemaId);
  if (validate && !validate(v) && problems.length < 10) {
    problems.push(`${c.topic} #${m.sequence}: ${ajv.errorsText(validate.errors)}`);
  }
  if (v !== null && typeof v === "object" && typeof v.t === "number") {
    timed += 1;
    if (m.logTime !== BigInt(Math.round(v.t * 1e9))) offTime += 1;
  }
}
await file.close();
console.log(JSON.stringify({ channels, metadata, messages, timed, off_time: offTime,
                             out_of_order: outOfOrder, problems }));

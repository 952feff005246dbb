// Reads an MCAP file with the TypeScript reader (@mcap/core) twice: through its
// summary (McapIndexedReader, chunk and message indexes) and record by record
// (McapStreamReader, chunk CRCs checked). Prints one JSON object: for each reader, per
// topic, the message count and a digest of the messages (see digest); the statistics
// record's counts; the metadata names.
//   node tests/ts/read_mcap.mjs FILE.mcap
import { createHash } from "node:crypto";
import { open, readFile } from "node:fs/promises";
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { decompress as zstd } from "fzstd";
import lz4 from "lz4js";

const decompressHandlers = {
  zstd: (buf, size) => zstd(buf, new Uint8Array(Number(size))),
  lz4: (buf) => Uint8Array.from(lz4.decompress(buf)),
};

// Per topic: count, and SHA-256 over one line per message ("log_time sequence
// sha256(data)") in the order read, or sorted (the indexed reader reads in log-time
// order, which need not be the file's).
function digest(sorted) {
  const topics = new Map();
  return {
    add(topic, m) {
      if (!topics.has(topic)) topics.set(topic, []);
      const data = createHash("sha256").update(m.data).digest("hex");
      topics.get(topic).push(`${m.logTime} ${m.sequence} ${data}`);
    },
    done() {
      const out = {};
      for (const [k, lines] of [...topics].sort()) {
        if (sorted) lines.sort();
        out[k] = [lines.length, createHash("sha256").update(lines.join("\n")).digest("hex")];
      }
      return out;
    },
  };
}

const path = process.argv[2];
const fh = await open(path, "r");
const readable = {
  size: async () => BigInt((await fh.stat()).size),
  read: async (offset, size) => {
    const buf = Buffer.alloc(Number(size));
    await fh.read(buf, 0, Number(size), Number(offset));
    return buf;
  },
};
const indexed = await McapIndexedReader.Initialize({ readable, decompressHandlers });
const byIndex = digest(true);
for await (const m of indexed.readMessages({ validateCrcs: true })) {
  byIndex.add(indexed.channelsById.get(m.channelId).topic, m);
}
const metadata = [];
for await (const m of indexed.readMetadata()) metadata.push(m.name);
await fh.close();

const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
stream.append(await readFile(path));
const channels = new Map();
const byStream = digest(false);
let records = 0;
for (let r; (r = stream.nextRecord()); ) {
  records += 1;
  if (r.type === "Channel") channels.set(r.id, r.topic);
  if (r.type === "Message") byStream.add(channels.get(r.channelId), r);
}
if (!stream.done()) throw new Error(`${path}: the stream reader did not reach the end`);
const s = indexed.statistics;
console.log(
  JSON.stringify({
    indexed: byIndex.done(),
    stream: byStream.done(),
    statistics: s && {
      messages: Number(s.messageCount),
      chunks: s.chunkCount,
      channels: s.channelCount,
      attachments: s.attachmentCount,
      metadata: s.metadataCount,
    },
    chunk_indexes: indexed.chunkIndexes.length,
    metadata,
    records,
  }),
);

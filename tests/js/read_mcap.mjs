// An MCAP reader independent of navd's Python: the TypeScript @mcap/core reader under Node.
//
//   node read_mcap.mjs FILE.mcap      -> one JSON object on stdout
//
// "stream": McapStreamReader over the whole file (tolerates a file cut short: it reads up to
// the last whole record). "indexed": McapIndexedReader (needs the summary and footer; null when
// the file is not finalised, with "indexed_error" saying why). Each part gives channels
// (topic/schema/encoding), message counts per topic, CAN frames per CAN topic (the "n" of
// navd.CanFrameBatch, 1 for navd.CanFrame), attachments, metadata, first/last log time (ns, as
// strings: they exceed 2^53) and, for the stream, whether the file ended cleanly.
// Decompression in plain JavaScript (fzstd, lz4js): nothing compiled or downloaded at install.
import { open, readFile } from "node:fs/promises";
import { createHash } from "node:crypto";
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { decompress as zstdDecompress } from "fzstd";
import lz4 from "lz4js";

const decompressHandlers = {
  zstd: (buffer, size) => zstdDecompress(buffer, new Uint8Array(Number(size))),
  lz4: (buffer, size) => lz4.decompress(buffer, Number(size)),
};

const textDecoder = new TextDecoder();

function tally(acc, channel, message) {
  const topic = channel.topic;
  acc.counts[topic] = (acc.counts[topic] ?? 0) + 1;
  const t = message.logTime;
  if (acc.first === undefined || t < acc.first) acc.first = t;
  if (acc.last === undefined || t > acc.last) acc.last = t;
  let body;
  try {
    body = JSON.parse(textDecoder.decode(message.data));
  } catch {
    acc.json_errors += 1;
    return;
  }
  if (topic.startsWith("/can/")) {
    acc.can_frames[topic] = (acc.can_frames[topic] ?? 0) + (body.n ?? 1);
  }
}

function newAcc() {
  return { counts: {}, can_frames: {}, json_errors: 0, first: undefined, last: undefined };
}

function finish(acc, channels, schemas, attachments, metadata) {
  return {
    channels: [...channels.values()].map((c) => ({
      id: c.id,
      topic: c.topic,
      encoding: c.messageEncoding,
      schema: schemas.get(c.schemaId)?.name ?? "",
      schema_encoding: schemas.get(c.schemaId)?.encoding ?? "",
    })),
    counts: acc.counts,
    can_frames: acc.can_frames,
    json_errors: acc.json_errors,
    messages: Object.values(acc.counts).reduce((a, b) => a + b, 0),
    first_log_time: acc.first?.toString() ?? null,
    last_log_time: acc.last?.toString() ?? null,
    attachments,
    metadata,
  };
}

function attachmentInfo(a) {
  return {
    name: a.name,
    media_type: a.mediaType,
    size: a.data.byteLength,
    sha256: createHash("sha256").update(a.data).digest("hex"),
  };
}

function readStream(bytes) {
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  const channels = new Map();
  const schemas = new Map();
  const attachments = [];
  const metadata = [];
  const acc = newAcc();
  let error = null;
  let library = null;
  reader.append(bytes);
  try {
    for (let rec; (rec = reader.nextRecord()); ) {
      switch (rec.type) {
        case "Header":
          library = rec.library;
          break;
        case "Schema":
          schemas.set(rec.id, rec);
          break;
        case "Channel":
          channels.set(rec.id, rec);
          break;
        case "Message":
          tally(acc, channels.get(rec.channelId), rec);
          break;
        case "Attachment":
          attachments.push(attachmentInfo(rec));
          break;
        case "Metadata":
          metadata.push({ name: rec.name, metadata: Object.fromEntries(rec.metadata) });
          break;
        default:
          break;
      }
    }
  } catch (e) {
    error = String(e?.message ?? e);
  }
  return {
    ...finish(acc, channels, schemas, attachments, metadata),
    library,
    complete: reader.done(),
    bytes_unparsed: reader.bytesRemaining(),
    error,
  };
}

async function readIndexed(path) {
  const fh = await open(path, "r");
  try {
    const readable = {
      size: async () => BigInt((await fh.stat()).size),
      read: async (offset, size) => {
        const buf = new Uint8Array(Number(size));
        await fh.read(buf, 0, Number(size), Number(offset));
        return buf;
      },
    };
    const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
    const acc = newAcc();
    for await (const m of reader.readMessages()) {
      tally(acc, reader.channelsById.get(m.channelId), m);
    }
    const attachments = [];
    for await (const a of reader.readAttachments()) attachments.push(attachmentInfo(a));
    const metadata = [];
    for await (const m of reader.readMetadata()) {
      metadata.push({ name: m.name, metadata: Object.fromEntries(m.metadata) });
    }
    return {
      ...finish(acc, reader.channelsById, reader.schemasById, attachments, metadata),
      statistics_message_count: reader.statistics?.messageCount?.toString() ?? null,
      chunks: reader.chunkIndexes.length,
    };
  } finally {
    await fh.close();
  }
}

const path = process.argv[2];
if (!path) {
  console.error("usage: node read_mcap.mjs FILE.mcap");
  process.exit(2);
}
const out = { file: path, stream: readStream(new Uint8Array(await readFile(path))), indexed: null };
try {
  out.indexed = await readIndexed(path);
} catch (e) {
  out.indexed_error = String(e?.message ?? e);
}
process.stdout.write(JSON.stringify(out) + "\n");

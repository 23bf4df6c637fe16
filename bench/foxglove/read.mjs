// A drive's MCAP read as Foxglove reads ROS 2 MCAP files: @mcap/core's indexed reader,
// @foxglove/rosmsg's ros2msg parser and @foxglove/rosmsg2-serialization's CDR reader, none of
// them opm_control's or Python's. Every message is decoded; prints one JSON object (profile,
// channels, messages per topic, failures) and exits 1 when a message fails to decode.
//
//   cd bench/foxglove && npm install && node read.mjs ../../out/demo/drive/drive.mcap
import { McapIndexedReader } from "@mcap/core";
import { parse } from "@foxglove/rosmsg";
import { MessageReader } from "@foxglove/rosmsg2-serialization";
import { decompress } from "fzstd";
import { open } from "node:fs/promises";

const file = await open(process.argv[2], "r");
const size = (await file.stat()).size;
const readable = {
  size: async () => BigInt(size),
  read: async (offset, length) => {
    const buf = Buffer.alloc(Number(length));
    await file.read(buf, 0, Number(length), Number(offset));
    return new Uint8Array(buf.buffer, buf.byteOffset, buf.byteLength);
  },
};
const reader = await McapIndexedReader.Initialize({
  readable,
  decompressHandlers: { zstd: (data, n) => decompress(data, new Uint8Array(Number(n))) },
});
const channels = new Map();
for (const [id, ch] of reader.channelsById) {
  const schema = reader.schemasById.get(ch.schemaId);
  const definitions = parse(new TextDecoder().decode(schema.data), { ros2: true });
  channels.set(id, { topic: ch.topic, reader: new MessageReader(definitions) });
}
const messages = {};
const failures = [];
for await (const m of reader.readMessages()) {
  const ch = channels.get(m.channelId);
  try {
    ch.reader.readMessage(m.data);
    messages[ch.topic] = (messages[ch.topic] ?? 0) + 1;
  } catch (err) {
    failures.push(`${ch.topic}: ${err.message}`);
  }
}
const total = Object.values(messages).reduce((a, b) => a + b, 0);
console.log(JSON.stringify({ file: process.argv[2], profile: reader.header.profile,
  channels: channels.size, decoded: total, failed: failures.length,
  first_failures: failures.slice(0, 5), messages }, null, 1));
process.exit(failures.length ? 1 : 0);

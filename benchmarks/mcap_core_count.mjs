// For each file named on stdin (one per line): how many messages @mcap/core reads from it,
// indexed (as Foxglove opens a file with a summary) and streamed; prints one JSON line per file.
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";
import { open, readFile } from "node:fs/promises";
import readline from "node:readline";

const decompressHandlers = await loadDecompressHandlers();

async function indexed(path) {
  const handle = await open(path, "r");
  try {
    const reader = await McapIndexedReader.Initialize({ readable: new FileHandleReadable(handle), decompressHandlers });
    let n = 0;
    for await (const _ of reader.readMessages()) n++;
    return n;
  } catch (e) { return "error: " + String(e.message || e).slice(0, 120); }
  finally { await handle.close(); }
}

async function streamed(path) {
  try {
    const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
    reader.append(await readFile(path));
    let n = 0, rec;
    while ((rec = reader.nextRecord()) !== undefined) if (rec.type === "Message") n++;
    return reader.done() ? n : "incomplete: " + n;
  } catch (e) { return "error: " + String(e.message || e).slice(0, 120); }
}

const rl = readline.createInterface({ input: process.stdin });
for await (const line of rl) {
  if (!line) continue;
  console.log(JSON.stringify({ path: line, indexed: await indexed(line), streamed: await streamed(line) }));
}

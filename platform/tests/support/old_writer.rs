//! The clip writer as it was before our own MCAP writer: the `mcap` crate's `Writer` with the
//! options, channels, schemas, metadata and chunk closing of the old `ClipWriter` (kept here,
//! for the tests only, as the reference the new writer's files are compared with and timed
//! against).

use mesopic_platform::recording::schema::{self, SceneTruth, Telemetry};
use mesopic_platform::recording::CLIP_METADATA_NAME;
use mesopic_platform::{FrameFormat, FrameInfo, RawFrameBuf};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

/// The old writer's I/O buffer (writer.rs `FILE_BUFFER`).
const FILE_BUFFER: usize = 2 << 20;

/// The old `ClipWriter`'s write path, without its failure handling.
#[allow(dead_code)] // Each test uses some of it.
pub struct OldWriter {
    mcap: mcap::Writer<BufWriter<File>>,
    format: FrameFormat,
    raw: u16,
    processed: Option<(u16, usize, usize)>,
    telemetry: Option<u16>,
    scene: Option<u16>,
    bytes: Vec<u8>,
    text: String,
    seq: u32,
    every_frames: u32,
    since_flush: u32,
    chunk_size: u64,
    chunk_bytes: u64,
}

#[allow(dead_code)]
impl OldWriter {
    /// The old `ClipWriter::create`: channel metadata, schema ids in the same order.
    pub fn create(
        path: &Path,
        format: FrameFormat,
        options: &mesopic_platform::recording::RecordingOptions,
    ) -> OldWriter {
        let mut mcap = mcap::WriteOptions::new()
            .compression(None)
            .chunk_size(None)
            .profile("")
            .library(concat!("mesopic-platform/", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::with_capacity(
                FILE_BUFFER,
                File::create(path).unwrap(),
            ))
            .unwrap();
        let mut meta = BTreeMap::new();
        meta.insert("width".to_string(), format.width.to_string());
        meta.insert("height".to_string(), format.height.to_string());
        meta.insert("bit_depth".to_string(), format.bit_depth.to_string());
        meta.insert("black_level".to_string(), format.black_level.to_string());
        meta.insert("white_level".to_string(), format.white_level.to_string());
        meta.insert("cfa".to_string(), format.cfa.to_string());
        let s = mcap
            .add_schema(
                schema::RAW_SCHEMA_NAME,
                "ros2msg",
                schema::RAW_SCHEMA.as_bytes(),
            )
            .unwrap();
        let raw = mcap
            .add_channel(s, schema::RAW_TOPIC, "cdr", &meta)
            .unwrap();
        let json = |mcap: &mut mcap::Writer<_>, name: &str, body: &str, topic: &str| {
            let id = mcap
                .add_schema(name, "jsonschema", body.as_bytes())
                .unwrap();
            mcap.add_channel(id, topic, "json", &BTreeMap::new())
                .unwrap()
        };
        let processed = options.processed.map(|(w, h)| {
            let id = json(
                &mut mcap,
                schema::PROCESSED_SCHEMA_NAME,
                schema::PROCESSED_SCHEMA,
                schema::PROCESSED_TOPIC,
            );
            (id, w, h)
        });
        let telemetry = options.telemetry.then(|| {
            json(
                &mut mcap,
                schema::TELEMETRY_SCHEMA_NAME,
                schema::TELEMETRY_SCHEMA,
                schema::TELEMETRY_TOPIC,
            )
        });
        let scene = options.scene.then(|| {
            json(
                &mut mcap,
                schema::SCENE_SCHEMA_NAME,
                schema::SCENE_SCHEMA,
                schema::SCENE_TOPIC,
            )
        });
        if !options.metadata.is_empty() {
            mcap.write_metadata(&mcap::records::Metadata {
                name: CLIP_METADATA_NAME.to_string(),
                metadata: options.metadata.clone(),
            })
            .unwrap();
        }
        mcap.flush().unwrap();
        let processed_bytes = options
            .processed
            .map_or(0, |(w, h)| schema::processed_message_capacity(w, h));
        OldWriter {
            mcap,
            format,
            raw,
            processed,
            telemetry,
            scene,
            bytes: Vec::with_capacity(schema::raw_message_capacity(&format).max(processed_bytes)),
            text: String::with_capacity(4096),
            seq: 0,
            every_frames: options.flush_every_frames,
            since_flush: 0,
            chunk_size: options.chunk_size.max(1),
            chunk_bytes: 0,
        }
    }

    fn put(&mut self, channel_id: u16, t: u64, text: bool, raw: bool) {
        self.seq = self.seq.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.seq,
            log_time: t,
            publish_time: t,
        };
        let data = if text {
            self.text.as_bytes()
        } else {
            &self.bytes[..]
        };
        let len = data.len() as u64;
        self.mcap.write_to_known_channel(&header, data).unwrap();
        self.chunk_bytes += len;
        if raw {
            self.since_flush += 1;
        }
        let by_count = self.every_frames > 0 && self.since_flush >= self.every_frames;
        if by_count || self.chunk_bytes > self.chunk_size {
            self.mcap.flush().unwrap();
            self.since_flush = 0;
            self.chunk_bytes = 0;
        }
    }

    /// One raw frame.
    pub fn write_raw(&mut self, frame: &RawFrameBuf, info: &FrameInfo) {
        assert_eq!(frame.width(), self.format.width);
        schema::encode_raw(frame.format(), frame.data(), info, &mut self.bytes);
        self.put(self.raw, info.meta.timestamp_ns, false, true);
    }

    /// One processed frame.
    pub fn write_processed(&mut self, rgb: &[u8], t: u64) {
        let (id, w, h) = self.processed.unwrap();
        schema::encode_processed(rgb, w, h, t, &mut self.bytes);
        self.put(id, t, false, false);
    }

    /// One telemetry message.
    pub fn write_telemetry(&mut self, t: &Telemetry) {
        schema::encode_telemetry(t, &mut self.text);
        self.put(self.telemetry.unwrap(), t.timestamp_ns, true, false);
    }

    /// One scene-truth message.
    pub fn write_scene(&mut self, s: &SceneTruth) {
        schema::encode_scene(s, &mut self.text);
        self.put(self.scene.unwrap(), s.timestamp_ns, true, false);
    }

    /// The summary, footer and end magic.
    pub fn finish(mut self) {
        self.mcap.finish().unwrap();
    }
}

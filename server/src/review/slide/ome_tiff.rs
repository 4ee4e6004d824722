//! Pure: a slide as a tiled, pyramidal OME-TIFF, the format QuPath, OMERO, Bio-Formats and
//! OpenSlide read. BigTIFF (a slide may pass 4 GB), 512-px tiles, Deflate with the horizontal
//! predictor, RGB; the full resolution first with its OME-XML and physical pixel size, each
//! halving a reduced-resolution SubIFD of it (as Bio-Formats writes pyramids).

use std::io::{self, Seek, SeekFrom, Write};

use flate2::Compression;
use flate2::write::ZlibEncoder;

use super::pyramid::Rgb;

/// Tile side, pixels (a multiple of 16, as TIFF asks).
pub const TILE_PX: usize = 512;

/// The levels of a pyramid over `full`: itself, then halvings until both sides fit one tile.
pub fn levels(full: Rgb) -> Vec<Rgb> {
    let mut out = vec![full];
    while let Some(last) = out.last() {
        if last.width <= TILE_PX && last.height <= TILE_PX {
            break;
        }
        let next = last.halved();
        out.push(next);
    }
    out
}

/// What the OME-XML says of the image.
#[derive(Debug, Clone)]
pub struct Description<'a> {
    /// The image's name (the scan's sample id).
    pub name: &'a str,
    /// One full-resolution pixel at the sample, µm, if known.
    pub pixel_size_um: Option<f64>,
}

/// Writes `levels` (full resolution first) as an OME-TIFF into `out`.
pub fn write<W: Write + Seek>(
    out: &mut W,
    levels: &[Rgb],
    about: &Description<'_>,
) -> io::Result<()> {
    let Some(full) = levels.first() else {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            "no image to write",
        ));
    };
    // BigTIFF header: byte order, version 43, offset size 8, the first IFD's offset (patched).
    out.write_all(b"II")?;
    out.write_all(&43u16.to_le_bytes())?;
    out.write_all(&8u16.to_le_bytes())?;
    out.write_all(&0u16.to_le_bytes())?;
    out.write_all(&0u64.to_le_bytes())?;
    // Each reduced level's tiles and IFD first, so the full resolution's IFD can name them.
    let mut sub_ifds = Vec::new();
    for level in &levels[1..] {
        let tiles = write_tiles(out, level)?;
        sub_ifds.push(write_ifd(out, level, &tiles, Kind::Reduced)?);
    }
    let tiles = write_tiles(out, full)?;
    let xml = ome_xml(full, about);
    let first = write_ifd(
        out,
        full,
        &tiles,
        Kind::Full {
            xml: &xml,
            sub_ifds: &sub_ifds,
            pixel_size_um: about.pixel_size_um,
        },
    )?;
    out.seek(SeekFrom::Start(8))?;
    out.write_all(&first.to_le_bytes())?;
    out.seek(SeekFrom::End(0))?;
    Ok(())
}

/// The OME-XML of a one-plane RGB image.
fn ome_xml(full: &Rgb, about: &Description<'_>) -> String {
    let physical = about
        .pixel_size_um
        .filter(|p| p.is_finite() && *p > 0.0)
        .map(|p| {
            format!(
                r#" PhysicalSizeX="{p}" PhysicalSizeXUnit="µm" PhysicalSizeY="{p}" PhysicalSizeYUnit="µm""#
            )
        })
        .unwrap_or_default();
    format!(
        concat!(
            r#"<?xml version="1.0" encoding="UTF-8"?>"#,
            r#"<OME xmlns="http://www.openmicroscopy.org/Schemas/OME/2016-06" "#,
            r#"xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" "#,
            r#"xsi:schemaLocation="http://www.openmicroscopy.org/Schemas/OME/2016-06 "#,
            r#"http://www.openmicroscopy.org/Schemas/OME/2016-06/ome.xsd" Creator="bloodscan-server {version}">"#,
            r#"<Image ID="Image:0" Name="{name}">"#,
            r#"<Pixels ID="Pixels:0" DimensionOrder="XYCZT" Type="uint8" SizeX="{w}" SizeY="{h}" "#,
            r#"SizeC="3" SizeZ="1" SizeT="1" Interleaved="true"{physical}>"#,
            r#"<Channel ID="Channel:0:0" SamplesPerPixel="3"><LightPath/></Channel>"#,
            r#"<TiffData IFD="0" PlaneCount="1"/>"#,
            r#"</Pixels></Image></OME>"#
        ),
        version = env!("CARGO_PKG_VERSION"),
        name = xml_escaped(about.name),
        w = full.width,
        h = full.height,
        physical = physical,
    )
}

fn xml_escaped(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            c => out.push(c),
        }
    }
    out
}

/// Where a level's tiles went: offsets and byte counts, row by row.
struct Tiles {
    offsets: Vec<u64>,
    counts: Vec<u64>,
}

/// Writes `level`'s tiles (edge tiles padded with black to the full tile, as TIFF asks), each
/// predicted and deflated.
fn write_tiles<W: Write + Seek>(out: &mut W, level: &Rgb) -> io::Result<Tiles> {
    let (cols, rows) = (
        level.width.div_ceil(TILE_PX),
        level.height.div_ceil(TILE_PX),
    );
    let mut tiles = Tiles {
        offsets: Vec::with_capacity(cols * rows),
        counts: Vec::with_capacity(cols * rows),
    };
    let mut tile = vec![0u8; TILE_PX * TILE_PX * 3];
    for row in 0..rows {
        for col in 0..cols {
            tile.fill(0);
            let (x0, y0) = (col * TILE_PX, row * TILE_PX);
            let w = (level.width - x0).min(TILE_PX);
            for y in 0..(level.height - y0).min(TILE_PX) {
                let from = ((y0 + y) * level.width + x0) * 3;
                tile[y * TILE_PX * 3..][..w * 3].copy_from_slice(&level.data[from..from + w * 3]);
            }
            // The horizontal predictor: each sample less its channel's on the left.
            for line in tile.chunks_exact_mut(TILE_PX * 3) {
                for i in (3..line.len()).rev() {
                    line[i] = line[i].wrapping_sub(line[i - 3]);
                }
            }
            let mut z = ZlibEncoder::new(Vec::new(), Compression::new(6));
            z.write_all(&tile)?;
            let bytes = z.finish()?;
            tiles.offsets.push(out.stream_position()?);
            tiles.counts.push(bytes.len() as u64);
            out.write_all(&bytes)?;
        }
    }
    Ok(tiles)
}

/// Which IFD: the full resolution (with the OME-XML, the pixel size and the reduced levels)
/// or a reduced one.
enum Kind<'a> {
    Full {
        xml: &'a str,
        sub_ifds: &'a [u64],
        pixel_size_um: Option<f64>,
    },
    Reduced,
}

// TIFF field types.
const ASCII: u16 = 2;
const SHORT: u16 = 3;
const LONG: u16 = 4;
const RATIONAL: u16 = 5;
const LONG8: u16 = 16;
const IFD8: u16 = 18;

/// One IFD entry: tag, type, count and the value's bytes.
struct Entry {
    tag: u16,
    kind: u16,
    count: u64,
    bytes: Vec<u8>,
}

fn shorts(tag: u16, values: &[u16]) -> Entry {
    Entry {
        tag,
        kind: SHORT,
        count: values.len() as u64,
        bytes: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

fn long(tag: u16, value: u32) -> Entry {
    Entry {
        tag,
        kind: LONG,
        count: 1,
        bytes: value.to_le_bytes().to_vec(),
    }
}

fn longs8(tag: u16, kind: u16, values: &[u64]) -> Entry {
    Entry {
        tag,
        kind,
        count: values.len() as u64,
        bytes: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

fn ascii(tag: u16, text: &str) -> Entry {
    let mut bytes = text.as_bytes().to_vec();
    bytes.push(0);
    Entry {
        tag,
        kind: ASCII,
        count: bytes.len() as u64,
        bytes,
    }
}

/// Pixels per centimetre as a rational (TIFF's resolution), for a pixel of `um` µm.
fn per_cm(tag: u16, um: f64) -> Entry {
    let numerator = (10_000.0 / um * 1000.0)
        .round()
        .clamp(1.0, f64::from(u32::MAX)) as u32;
    Entry {
        tag,
        kind: RATIONAL,
        count: 1,
        bytes: [numerator.to_le_bytes(), 1000u32.to_le_bytes()].concat(),
    }
}

fn dimension(n: usize) -> io::Result<u32> {
    u32::try_from(n).map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, "image too large"))
}

/// Writes one IFD (values that do not fit in an entry first) and returns its offset.
fn write_ifd<W: Write + Seek>(
    out: &mut W,
    level: &Rgb,
    tiles: &Tiles,
    kind: Kind<'_>,
) -> io::Result<u64> {
    let tile = TILE_PX as u16;
    let mut entries = vec![
        long(254, u32::from(matches!(kind, Kind::Reduced))),
        long(256, dimension(level.width)?),
        long(257, dimension(level.height)?),
        shorts(258, &[8, 8, 8]),
        shorts(259, &[8]),
        shorts(262, &[2]),
        shorts(277, &[3]),
        shorts(284, &[1]),
        ascii(305, concat!("bloodscan-server ", env!("CARGO_PKG_VERSION"))),
        shorts(317, &[2]),
        shorts(322, &[tile]),
        shorts(323, &[tile]),
        longs8(324, LONG8, &tiles.offsets),
        longs8(325, LONG8, &tiles.counts),
    ];
    if let Kind::Full {
        xml,
        sub_ifds,
        pixel_size_um,
    } = kind
    {
        entries.push(ascii(270, xml));
        if let Some(um) = pixel_size_um.filter(|p| p.is_finite() && *p > 0.0) {
            entries.push(per_cm(282, um));
            entries.push(per_cm(283, um));
            entries.push(shorts(296, &[3]));
        }
        if !sub_ifds.is_empty() {
            entries.push(longs8(330, IFD8, sub_ifds));
        }
    }
    entries.sort_by_key(|e| e.tag);
    // Out-of-line values, each at an even offset.
    let mut values = Vec::with_capacity(entries.len());
    for e in &entries {
        if e.bytes.len() > 8 {
            if out.stream_position()? % 2 == 1 {
                out.write_all(&[0])?;
            }
            values.push(Some(out.stream_position()?));
            out.write_all(&e.bytes)?;
        } else {
            values.push(None);
        }
    }
    if out.stream_position()? % 2 == 1 {
        out.write_all(&[0])?;
    }
    let at = out.stream_position()?;
    out.write_all(&(entries.len() as u64).to_le_bytes())?;
    for (e, value) in entries.iter().zip(values) {
        out.write_all(&e.tag.to_le_bytes())?;
        out.write_all(&e.kind.to_le_bytes())?;
        out.write_all(&e.count.to_le_bytes())?;
        match value {
            Some(offset) => out.write_all(&offset.to_le_bytes())?,
            None => {
                let mut inline = [0u8; 8];
                inline[..e.bytes.len()].copy_from_slice(&e.bytes);
                out.write_all(&inline)?;
            }
        }
    }
    // No next IFD: the reduced levels hang off the first as SubIFDs.
    out.write_all(&0u64.to_le_bytes())?;
    Ok(at)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(width: usize, height: usize) -> Rgb {
        let mut data = Vec::with_capacity(width * height * 3);
        for y in 0..height {
            for x in 0..width {
                data.extend_from_slice(&[(x % 256) as u8, (y % 256) as u8, ((x + y) % 256) as u8]);
            }
        }
        Rgb {
            width,
            height,
            data,
        }
    }

    #[test]
    fn the_pyramid_halves_until_one_tile_holds_it() {
        let sizes: Vec<(usize, usize)> = levels(gradient(1500, 700))
            .iter()
            .map(|l| (l.width, l.height))
            .collect();
        assert_eq!(sizes.first(), Some(&(1500, 700)));
        let last = sizes.last().unwrap();
        assert!(last.0 <= TILE_PX && last.1 <= TILE_PX, "{sizes:?}");
        assert_eq!(sizes.len(), 3, "{sizes:?}");
    }

    #[test]
    fn a_written_file_is_bigtiff_whose_first_ifd_is_the_full_image_with_its_ome_xml() {
        let mut out = io::Cursor::new(Vec::new());
        let about = Description {
            name: "S<1>",
            pixel_size_um: Some(0.25),
        };
        write(&mut out, &levels(gradient(700, 600)), &about).unwrap();
        let bytes = out.into_inner();
        assert_eq!(&bytes[..4], b"II\x2b\x00");
        let first = u64::from_le_bytes(bytes[8..16].try_into().unwrap()) as usize;
        let count = u64::from_le_bytes(bytes[first..first + 8].try_into().unwrap()) as usize;
        let tags: Vec<u16> = (0..count)
            .map(|k| u16::from_le_bytes(bytes[first + 8 + k * 20..][..2].try_into().unwrap()))
            .collect();
        let mut sorted = tags.clone();
        sorted.sort_unstable();
        assert_eq!(tags, sorted, "tags ascending");
        assert!(
            tags.contains(&270) && tags.contains(&330) && tags.contains(&282),
            "{tags:?}"
        );
        let text = String::from_utf8_lossy(&bytes);
        assert!(text.contains(r#"PhysicalSizeX="0.25""#));
        assert!(text.contains(r#"Name="S&lt;1&gt;""#));
    }
}

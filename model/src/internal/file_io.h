// POSIX file helpers for the on-disk formats (.ssa, .ssm): an atomic writer (temporary file in
// the target's directory, fsync, rename) and a reader that knows the file size up front, so that
// callers can check every length field against the bytes that really exist before allocating.
#ifndef SYMSCAPE_INTERNAL_FILE_IO_H_
#define SYMSCAPE_INTERNAL_FILE_IO_H_

#include <cstddef>
#include <cstdint>
#include <string>

#include "absl/status/status.h"

namespace symscape::internal {

// Writes a new file at `path` without ever exposing a partial one: bytes go to a temporary file
// next to `path`; Commit() fsyncs it, renames it over `path` and fsyncs the directory. A writer
// destroyed without a successful Commit() removes its temporary file.
class AtomicFileWriter {
 public:
  AtomicFileWriter() = default;
  ~AtomicFileWriter();
  AtomicFileWriter(const AtomicFileWriter&) = delete;
  AtomicFileWriter& operator=(const AtomicFileWriter&) = delete;

  // Creates the temporary file. Errors carry the path and the OS error.
  absl::Status Open(const std::string& path);
  // Appends `size` bytes.
  absl::Status Write(const void* data, size_t size);
  // Overwrites bytes already written at `offset` (used to fill in a header last).
  absl::Status WriteAt(uint64_t offset, const void* data, size_t size);
  absl::Status Commit();

 private:
  void Abandon();

  std::string path_;
  std::string temp_path_;
  int fd_ = -1;
};

// Sequential reader over a regular file whose size is known at open time.
class FileReader {
 public:
  FileReader() = default;
  ~FileReader();
  FileReader(const FileReader&) = delete;
  FileReader& operator=(const FileReader&) = delete;

  // NotFound when the file does not exist; FailedPrecondition when it is not a regular file.
  absl::Status Open(const std::string& path);
  uint64_t size() const { return size_; }
  uint64_t position() const { return position_; }
  uint64_t remaining() const { return size_ - position_; }
  const std::string& path() const { return path_; }

  // Reads exactly `size` bytes. The caller checks `size <= remaining()` first; a short read
  // (the file shrank underneath us) is DataLoss, an OS error keeps its errno-derived code.
  absl::Status Read(void* data, size_t size);
  // Reads exactly `size` bytes at `offset` without moving the position; safe to call from several
  // threads at once (pread). Same errors as Read().
  absl::Status ReadAt(uint64_t offset, void* data, size_t size) const;
  // Moves the position forward by `size` bytes (<= remaining()), e.g. past bytes read by ReadAt.
  void Skip(uint64_t size) { position_ += size < remaining() ? size : remaining(); }

 private:
  std::string path_;
  int fd_ = -1;
  uint64_t size_ = 0;
  uint64_t position_ = 0;
};

// Asks the kernel to back a freshly allocated, not yet touched buffer of `size` bytes with
// transparent huge pages (Debian's THP default is "madvise": nothing happens without this hint).
// Measured on the development VM for a 320 MB model: reading into 4 KiB pages spent ~1.3 s in page
// faults and made a pass over the data (the checksum, every fit later) ~8x slower through TLB
// misses. Buffers under 8 MiB are left alone. Only a hint: failure changes nothing.
void AdviseHugePages(void* data, size_t size);

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_FILE_IO_H_

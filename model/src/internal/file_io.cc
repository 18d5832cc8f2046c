#include "internal/file_io.h"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstdlib>
#include <vector>

#include "absl/strings/str_cat.h"
#include "symscape/status_macros.h"

namespace symscape::internal {
namespace {

std::string DirectoryOf(const std::string& path) {
  const size_t slash = path.find_last_of('/');
  if (slash == std::string::npos) return ".";
  if (slash == 0) return "/";
  return path.substr(0, slash);
}

// The kernel caps one read()/write() at a little under 2 GiB; stay well below.
constexpr size_t kMaxIoChunk = size_t{1} << 30;
constexpr size_t kHugePageHintBytes = size_t{8} << 20;
constexpr uintptr_t kHugePageBytes = uintptr_t{2} << 20;

}  // namespace

// ----------------------------------------------------------------------------------------------
// AtomicFileWriter

AtomicFileWriter::~AtomicFileWriter() { Abandon(); }

void AtomicFileWriter::Abandon() {
  if (fd_ >= 0) {
    close(fd_);
    fd_ = -1;
  }
  if (!temp_path_.empty()) {
    unlink(temp_path_.c_str());
    temp_path_.clear();
  }
}

absl::Status AtomicFileWriter::Open(const std::string& path) {
  Abandon();
  path_ = path;
  if (path.empty()) return absl::InvalidArgumentError("cannot write a file with an empty path");
  // mkstemp in the target's directory, so that rename() never crosses a file system.
  std::string templ = path + ".tmp.XXXXXX";
  std::vector<char> buffer(templ.begin(), templ.end());
  buffer.push_back('\0');
  const int fd = mkstemp(buffer.data());
  if (fd < 0) {
    return absl::ErrnoToStatus(errno, absl::StrCat("cannot create a temporary file for ", path));
  }
  fd_ = fd;
  temp_path_ = buffer.data();
  // mkstemp creates 0600; a model or data file is meant to be readable like any other output.
  mode_t mask = umask(0);
  umask(mask);
  if (fchmod(fd_, 0666 & ~mask) != 0) {
    const int error = errno;
    Abandon();
    return absl::ErrnoToStatus(error, absl::StrCat("cannot set permissions on ", temp_path_));
  }
  return absl::OkStatus();
}

absl::Status AtomicFileWriter::Write(const void* data, size_t size) {
  if (fd_ < 0) return absl::FailedPreconditionError("AtomicFileWriter::Write before Open");
  const char* p = static_cast<const char*>(data);
  while (size > 0) {
    const ssize_t n = write(fd_, p, size < kMaxIoChunk ? size : kMaxIoChunk);
    if (n < 0) {
      if (errno == EINTR) continue;
      return absl::ErrnoToStatus(errno, absl::StrCat("cannot write ", temp_path_));
    }
    p += n;
    size -= static_cast<size_t>(n);
  }
  return absl::OkStatus();
}

absl::Status AtomicFileWriter::WriteAt(uint64_t offset, const void* data, size_t size) {
  if (fd_ < 0) return absl::FailedPreconditionError("AtomicFileWriter::WriteAt before Open");
  const char* p = static_cast<const char*>(data);
  while (size > 0) {
    const ssize_t n =
        pwrite(fd_, p, size < kMaxIoChunk ? size : kMaxIoChunk, static_cast<off_t>(offset));
    if (n < 0) {
      if (errno == EINTR) continue;
      return absl::ErrnoToStatus(errno, absl::StrCat("cannot write ", temp_path_));
    }
    p += n;
    size -= static_cast<size_t>(n);
    offset += static_cast<uint64_t>(n);
  }
  return absl::OkStatus();
}

absl::Status AtomicFileWriter::Commit() {
  if (fd_ < 0) return absl::FailedPreconditionError("AtomicFileWriter::Commit before Open");
  if (fsync(fd_) != 0) {
    const int error = errno;
    Abandon();
    return absl::ErrnoToStatus(error, absl::StrCat("cannot fsync ", temp_path_));
  }
  const int fd = fd_;
  fd_ = -1;
  if (close(fd) != 0) {
    const int error = errno;
    Abandon();
    return absl::ErrnoToStatus(error, absl::StrCat("cannot close ", temp_path_));
  }
  if (rename(temp_path_.c_str(), path_.c_str()) != 0) {
    const int error = errno;
    Abandon();
    return absl::ErrnoToStatus(error, absl::StrCat("cannot rename ", temp_path_, " to ", path_));
  }
  temp_path_.clear();
  // Make the rename itself durable. Failing to open the directory (e.g. no read permission) does
  // not undo a completed rename, so it is not an error.
  const int dir_fd = open(DirectoryOf(path_).c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (dir_fd >= 0) {
    const int rc = fsync(dir_fd);
    const int error = errno;
    close(dir_fd);
    if (rc != 0 && error != EINVAL) {
      return absl::ErrnoToStatus(error, absl::StrCat("cannot fsync the directory of ", path_));
    }
  }
  return absl::OkStatus();
}

// ----------------------------------------------------------------------------------------------
// FileReader

FileReader::~FileReader() {
  if (fd_ >= 0) close(fd_);
}

absl::Status FileReader::Open(const std::string& path) {
  if (fd_ >= 0) close(fd_);
  fd_ = -1;
  path_ = path;
  size_ = position_ = 0;
  const int fd = open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) return absl::ErrnoToStatus(errno, absl::StrCat("cannot open ", path));
  struct stat st;
  if (fstat(fd, &st) != 0) {
    const int error = errno;
    close(fd);
    return absl::ErrnoToStatus(error, absl::StrCat("cannot stat ", path));
  }
  if (!S_ISREG(st.st_mode)) {
    close(fd);
    return absl::FailedPreconditionError(absl::StrCat(path, " is not a regular file"));
  }
  fd_ = fd;
  size_ = static_cast<uint64_t>(st.st_size);
  // Our formats are read front to back once: ask for aggressive read-ahead (a hint only).
  posix_fadvise(fd_, 0, 0, POSIX_FADV_SEQUENTIAL);
  return absl::OkStatus();
}

absl::Status FileReader::Read(void* data, size_t size) {
  if (fd_ < 0) return absl::FailedPreconditionError("FileReader::Read before Open");
  if (size > remaining()) {
    return absl::DataLossError(absl::StrCat(path_, ": read of ", size, " bytes at offset ",
                                            position_, " past the end (", size_, " bytes)"));
  }
  // pread at our own position, not read(): ReadAt() and Skip() leave the descriptor's offset
  // where it was.
  SYMSCAPE_RETURN_IF_ERROR(ReadAt(position_, data, size));
  position_ += size;
  return absl::OkStatus();
}

absl::Status FileReader::ReadAt(uint64_t offset, void* data, size_t size) const {
  if (fd_ < 0) return absl::FailedPreconditionError("FileReader::ReadAt before Open");
  if (offset > size_ || size > size_ - offset) {
    return absl::DataLossError(absl::StrCat(path_, ": read of ", size, " bytes at offset ", offset,
                                            " past the end (", size_, " bytes)"));
  }
  char* p = static_cast<char*>(data);
  while (size > 0) {
    const ssize_t n =
        pread(fd_, p, size < kMaxIoChunk ? size : kMaxIoChunk, static_cast<off_t>(offset));
    if (n < 0) {
      if (errno == EINTR) continue;
      return absl::ErrnoToStatus(errno, absl::StrCat("cannot read ", path_));
    }
    if (n == 0) {
      return absl::DataLossError(
          absl::StrCat(path_, ": file ended at offset ", offset, " while being read"));
    }
    p += n;
    size -= static_cast<size_t>(n);
    offset += static_cast<uint64_t>(n);
  }
  return absl::OkStatus();
}

// ----------------------------------------------------------------------------------------------
// AdviseHugePages

void AdviseHugePages(void* data, size_t size) {
#ifdef MADV_HUGEPAGE
  if (size < kHugePageHintBytes) return;
  // Only whole huge pages inside the buffer: the hint must not reach memory that is not ours.
  const uintptr_t first = reinterpret_cast<uintptr_t>(data);
  const uintptr_t begin = (first + kHugePageBytes - 1) & ~(kHugePageBytes - 1);
  const uintptr_t end = (first + size) & ~(kHugePageBytes - 1);
  if (end > begin) madvise(reinterpret_cast<void*>(begin), end - begin, MADV_HUGEPAGE);
#else
  (void)data;
  (void)size;
#endif
}

}  // namespace symscape::internal

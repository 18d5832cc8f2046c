// libFuzzer entry point of the request fuzz target (clang builds only).
#include <cstddef>
#include <cstdint>

#include "request_fuzz.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  symscape::fuzz::RunOneInput(data, size);
  return 0;
}
